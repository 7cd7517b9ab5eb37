//! Every parser of user files, fed arbitrary bytes and mutations of valid
//! files: each returns Ok or an error that names the file, and never panics.

mod common;

use std::path::Path;

use proptest::prelude::*;
use semapp_core::dataset::{read_npy, write_npy, write_scene, NpyRows, Scene, SemanticRows};
use semapp_core::import::read_map_scales;
use semapp_core::priors::read_density_csv;
use semapp_core::semantics::{
    load_colour_map, load_index_map, ClassSet, ColourTolerance, LabelMap,
};
use semapp_core::tracks::{read_sdd_annotations, read_track_csv, SddOptions, SddScales};

const LABELMAP: &str = "# label:color_rgb:parts:actions\nbackground:0,0,0::\n\
    pedestrian area:128,64,128::\nroad:70,70,70::\n";
const SDD: &str = "0 10 20 30 40 0 0 0 0 \"Pedestrian\"\n0 12 22 32 42 1 0 0 0 \"Pedestrian\"\n\
    1 100 120 110 130 0 0 1 1 \"Biker\"\n";
const TRACKS: &str = "track_id,t_s,x_m,y_m\n1,0.0,1.0,2.0\n1,0.5,1.5,2.0\n2,0.0,3.0,4.0\n";
const SCALES_YAML: &str = "coupa:\n   video0:\n      scale: 0.027\n      certainty: 1.0\n";
const DENSITY: &str = "0,255,0\n0,0,510\n255,0,0\n";
const MAP_SCALES: &str = "map,sdd_scene,sdd_video,sdd_frame_width,sdd_frame_height,sdd_m_per_px,\
    map_width,map_height,map_m_per_px,grid_width,grid_height,grid_m_per_cell\n\
    stanford_coupa0,coupa,0,1980,1093,0.027,1980,1093,0.027,54,30,1.0\n";

/// A valid file's bytes with some bytes flipped, cut or repeated.
fn mutated(valid: Vec<u8>) -> impl Strategy<Value = Vec<u8>> {
    let n = valid.len().max(1);
    (
        prop::collection::vec((0..n, any::<u8>()), 0..6),
        0..=n,
        prop::bool::ANY,
    )
        .prop_map(move |(flips, cut, repeat)| {
            let mut b = valid.clone();
            for (i, v) in flips {
                if i < b.len() {
                    b[i] = v;
                }
            }
            b.truncate(cut.max(1));
            if repeat {
                let head = b[..b.len() / 2].to_vec();
                b.extend(head);
            }
            b
        })
}

/// Arbitrary bytes, or a mutation of `valid`.
fn input(valid: &[u8]) -> impl Strategy<Value = Vec<u8>> {
    prop_oneof![
        prop::collection::vec(any::<u8>(), 0..512),
        mutated(valid.to_vec()),
        mutated(valid.to_vec()),
    ]
}

/// Writes `bytes` to a fresh file named `name`, runs `parse` on it, and
/// checks that an error names the file.
fn check<T, E: std::fmt::Display>(
    name: &str,
    bytes: &[u8],
    parse: impl Fn(&Path) -> Result<T, E>,
) -> Result<(), TestCaseError> {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(name);
    std::fs::write(&path, bytes).unwrap();
    if let Err(e) = parse(&path) {
        let msg = e.to_string();
        prop_assert!(msg.contains(name), "error does not name {}: {}", name, msg);
    }
    Ok(())
}

fn png_bytes(img: image::RgbImage) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

fn valid_png() -> Vec<u8> {
    png_bytes(image::RgbImage::from_fn(6, 4, |x, _| {
        if x < 3 {
            image::Rgb([128, 64, 128])
        } else {
            image::Rgb([70, 70, 70])
        }
    }))
}

fn valid_npy() -> Vec<u8> {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("a.npy");
    write_npy(&p, &[2, 3], &[0.0, 1.0, 2.0, 3.0, 4.0, 5.0]).unwrap();
    std::fs::read(p).unwrap()
}

fn valid_semantics_npy() -> Vec<u8> {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("s.npy");
    write_npy(&p, &[2, 2, 3], &[0.5; 12]).unwrap();
    std::fs::read(p).unwrap()
}

fn valid_scene_toml() -> Vec<u8> {
    let dir = tempfile::tempdir().unwrap();
    write_scene(dir.path(), &common::stripes("s", 0), false).unwrap();
    std::fs::read(dir.path().join("s/scene.toml")).unwrap()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 96, ..ProptestConfig::default() })]

    #[test]
    fn labelmap(bytes in input(LABELMAP.as_bytes())) {
        check("labelmap.txt", &bytes, LabelMap::read)?;
    }

    #[test]
    fn sdd_annotations(bytes in input(SDD.as_bytes())) {
        let opts = SddOptions::pedestrians(0.05);
        check("annotations.txt", &bytes, |p| read_sdd_annotations(p, &opts))?;
    }

    #[test]
    fn track_csv(bytes in input(TRACKS.as_bytes())) {
        check("tracks.csv", &bytes, read_track_csv)?;
    }

    #[test]
    fn sdd_scales(bytes in input(SCALES_YAML.as_bytes())) {
        check("estimated_scales.yaml", &bytes, SddScales::read)?;
    }

    #[test]
    fn density_csv(bytes in input(DENSITY.as_bytes())) {
        check("humandensity-x-new.csv", &bytes, read_density_csv)?;
    }

    #[test]
    fn map_scales_csv(bytes in input(MAP_SCALES.as_bytes())) {
        check("scales.csv", &bytes, read_map_scales)?;
    }

    #[test]
    fn npy(bytes in input(&valid_npy())) {
        check("grid.npy", &bytes, read_npy)?;
    }

    #[test]
    fn npy_rows(bytes in input(&valid_semantics_npy())) {
        check("semantics.npy", &bytes, |p| {
            let mut rows = NpyRows::open(p)?;
            let (_, _, h) = rows.shape();
            rows.rows(0, h)
        })?;
    }

    #[test]
    fn png_maps(bytes in input(&valid_png())) {
        let labels = LabelMap::parse(LABELMAP, Path::new("labelmap.txt")).unwrap();
        let set = ClassSet::from_labelmap("test", &labels, &[]);
        let tol = ColourTolerance { max_distance: 40.0, lenient: false };
        check("map.png", &bytes, |p| load_colour_map(p, &set, tol))?;
        check("index.png", &bytes, |p| load_index_map(p, &ClassSet::ynet5()))?;
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    /// A scene whose `scene.toml` is damaged fails to load, naming the file.
    #[test]
    fn scene_toml(bytes in input(&valid_scene_toml())) {
        let dir = tempfile::tempdir().unwrap();
        write_scene(dir.path(), &common::stripes("s", 0), false).unwrap();
        let toml = dir.path().join("s/scene.toml");
        std::fs::write(&toml, &bytes).unwrap();
        if let Err(e) = Scene::read(&dir.path().join("s")) {
            let msg = e.to_string();
            prop_assert!(msg.contains("/s/") || msg.contains("scene \"s\""), "{}", msg);
        }
    }
}
