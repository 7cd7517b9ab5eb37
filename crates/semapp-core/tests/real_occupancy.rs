//! The occupancy grid built from raw SDD annotations matches the semapp2
//! authors' precomputed grid on the same cells.

mod common;

use semapp_core::grid::Grid;
use semapp_core::priors::{
    build_priors, read_density_csv, BoxSmoothing, GridSpec, PriorOptions, PriorSmoothing,
};
use semapp_core::tracks::{read_sdd_annotations, SddOptions, SddScales};

fn correlation(video: &str, map: &str, cell_m: f64, smoothing: BoxSmoothing) -> f64 {
    let data = common::shared_data("raw_occupancy_matches_authors_grid").unwrap();
    let scales = SddScales::read(&data.join("sdd-opentraj/SDD/estimated_scales.yaml")).unwrap();
    let mpp = scales.get("gates", video).unwrap();
    let tracks = read_sdd_annotations(
        &data.join(format!("sdd-opentraj/SDD/gates/{video}/annotations.txt")),
        &SddOptions::pedestrians(mpp),
    )
    .unwrap();
    let mut authors: Grid = read_density_csv(&data.join(format!(
        "sdd-semapp2/maps/12semantics/stanford_{map}/humandensity-stanford_{map}-new.csv"
    )))
    .unwrap();
    let spec = GridSpec {
        width: authors.width(),
        height: authors.height(),
        cell_m,
    };
    let opts = PriorOptions {
        smoothing: PriorSmoothing {
            occupancy: smoothing,
            ..PriorSmoothing::NONE
        },
        ..Default::default()
    };
    let ours = build_priors(&tracks, &spec, &opts);
    smoothing.apply(&mut authors);
    common::pearson(ours.occupancy.data(), authors.data())
}

/// Our definition (distinct tracks entering each cell, segments traversed)
/// differs from the authors' (per-pixel distinct tracks, then the maximum
/// over each cell's pixels; no segments), so raw grids agree only roughly
/// (r of about 0.77 and 0.84). The paper always smooths the ground truth
/// (4x4 box, twice) before use; on the smoothed grids both definitions must
/// agree with r >= 0.95.
#[test]
fn raw_occupancy_matches_authors_grid() {
    if common::shared_data("raw_occupancy_matches_authors_grid").is_none() {
        return;
    }
    // Cell sizes of the authors' grids, from sdd-semapp2/scales.csv.
    for (video, map, cell) in [("video2", "gates2", 0.1359), ("video6", "gates6", 0.5101)] {
        let raw = correlation(video, map, cell, BoxSmoothing::NONE);
        let r = correlation(video, map, cell, BoxSmoothing { size: 4, passes: 2 });
        eprintln!("{map}: Pearson r = {r:.4} smoothed, {raw:.4} raw");
        assert!(r >= 0.95, "{map}: r = {r}");
        assert!(raw > 0.5, "{map}: raw r = {raw}");
    }
}
