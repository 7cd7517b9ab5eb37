//! Importing the real semapp2 maps and raw SDD videos (skips without ../shared/data).

mod common;

use semapp_core::import::{import_sdd, import_semapp2, ImportOptions};
use semapp_core::semantics::ChannelKind;

#[test]
fn semapp2_13_class_maps_import_with_ground_truth() {
    let Some(data) = common::shared_data("semapp2_13_class_maps_import_with_ground_truth") else {
        return;
    };
    let root = data.join("sdd-semapp2");
    let scenes = import_semapp2(
        &root.join("maps/12semantics"),
        &root.join("scales.csv"),
        &ImportOptions::default(),
        &|_, _| {},
    )
    .unwrap();
    assert_eq!(scenes.len(), 16);
    for s in &scenes {
        assert_eq!(s.meta.class_set.name, "sdd13");
        let set = &s.meta.class_set;
        // Exclusive fractions sum to 1 in every cell; overlays stay in [0, 1].
        let n = s.meta.width * s.meta.height;
        for cell in 0..n {
            let total: f32 = (0..set.len())
                .filter(|&c| set.channels[c].kind == ChannelKind::Exclusive)
                .map(|c| s.semantics.channel(c)[cell])
                .sum();
            assert!(
                (total - 1.0).abs() < 1e-4,
                "{}: cell {cell} sums to {total}",
                s.meta.name
            );
        }
        let no_gt = s.meta.name == "stanford_bookstore0" || s.meta.name == "stanford_bookstore4";
        assert_eq!(s.has_ground_truth(), !no_gt, "{}", s.meta.name);
        if let Some(occ) = &s.occupancy {
            assert!((occ.sum() - 1.0).abs() < 1e-4);
        }
    }
    // Imported speeds are physical: walking pace, as built from raw tracks.
    let gates2 = scenes
        .iter()
        .find(|s| s.meta.name == "stanford_gates2")
        .unwrap();
    let mut v: Vec<f32> = gates2
        .speed
        .as_ref()
        .unwrap()
        .data()
        .iter()
        .copied()
        .filter(|&v| v > 0.0)
        .collect();
    v.sort_by(f32::total_cmp);
    let median = v[v.len() / 2];
    assert!(
        (0.9..1.8).contains(&median),
        "gates2 median speed {median} m/s"
    );
    // coupa3: 1956 px at 0.02584 m/px = 50.5 m -> 126 cells of 0.4 m.
    let coupa3 = scenes
        .iter()
        .find(|s| s.meta.name == "stanford_coupa3")
        .unwrap();
    assert_eq!((coupa3.meta.width, coupa3.meta.height), (126, 69));
}

#[test]
fn semapp2_9_class_maps_import() {
    let Some(data) = common::shared_data("semapp2_9_class_maps_import") else {
        return;
    };
    let root = data.join("sdd-semapp2");
    // A strict import fails: five 9-class maps keep a few purple pixels (the
    // 13-class "intersection zone" blended into black) that no blend of two
    // 9-class colours explains. The error names the file and pixel.
    let strict = import_semapp2(
        &root.join("maps/semantics"),
        &root.join("scales.csv"),
        &ImportOptions::default(),
        &|_, _| {},
    );
    let msg = strict.unwrap_err().to_string();
    assert!(msg.contains("_colors.png: pixel (x="), "{msg}");
    let mut opts = ImportOptions::default();
    opts.tolerance.lenient = true;
    let scenes = import_semapp2(
        &root.join("maps/semantics"),
        &root.join("scales.csv"),
        &opts,
        &|_, _| {},
    )
    .unwrap();
    assert_eq!(scenes.len(), 16);
    assert!(scenes
        .iter()
        .all(|s| s.meta.class_set.name == "sdd9" && s.semantics.channels() == 9));
    let snapped: Vec<_> = scenes
        .iter()
        .filter(|s| s.meta.provenance.notes.contains("snapped"))
        .map(|s| s.meta.name.as_str())
        .collect();
    assert!(
        snapped.contains(&"stanford_nexus0") && snapped.len() <= 6,
        "{snapped:?}"
    );
}

#[test]
fn raw_sdd_with_ynet_masks_imports() {
    let Some(data) = common::shared_data("raw_sdd_with_ynet_masks_imports") else {
        return;
    };
    let scenes = import_sdd(
        &data.join("sdd-opentraj/SDD"),
        &data.join("sdd-ynet-masks"),
        &["Pedestrian".to_string()],
        &ImportOptions::default(),
        &|_, _| {},
    )
    .unwrap();
    assert_eq!(scenes.len(), 19);
    let mut moving = Vec::new();
    for s in &scenes {
        assert_eq!(s.semantics.channels(), 5);
        assert!(s.meta.track_count.unwrap() > 0, "{}", s.meta.name);
        let occ = s.occupancy.as_ref().unwrap();
        assert!((occ.sum() - 1.0).abs() < 1e-4, "{}", s.meta.name);
        let sp = s.speed.as_ref().unwrap();
        moving.extend(sp.data().iter().copied().filter(|&v| v > 0.0));
    }
    // Speeds are physical: the median walking speed over all cells is 0.5-2 m/s
    // (single scenes can be faster: deathCircle's "pedestrians" include riders).
    moving.sort_by(f32::total_cmp);
    let median = moving[moving.len() / 2];
    assert!((0.5..2.0).contains(&median), "median speed {median}");
}
