//! Behaviour of the simulator, on a few small scenes shared by the tests.

use std::sync::OnceLock;

use super::*;
use crate::grid::Grid;
use crate::priors::{build_priors, GridSpec, PriorOptions, PriorSmoothing};

fn small_config(seed: u64) -> SimConfig {
    let mut cfg = SimConfig {
        scenes: 3,
        seed,
        width_m: 64.0,
        height_m: 64.0,
        ..SimConfig::default()
    };
    cfg.behaviour.duration_s = 300.0;
    cfg.behaviour.arrival_rate = 0.7;
    cfg
}

fn scenes() -> &'static [SimScene] {
    static SCENES: OnceLock<Vec<SimScene>> = OnceLock::new();
    SCENES.get_or_init(|| {
        let cfg = small_config(11);
        (0..cfg.scenes).map(|i| simulate_scene(&cfg, i)).collect()
    })
}

/// Walks every recorded step in `step_m` pieces: (surface, metres).
fn walked(scene: &SimScene, step_m: f64, mut visit: impl FnMut(Surface, f64, (f64, f64))) {
    for t in &scene.tracks.tracks {
        for w in t.samples.windows(2) {
            let (a, b) = (w[0], w[1]);
            let len = (b.x - a.x).hypot(b.y - a.y);
            let n = (len / step_m).ceil().max(1.0) as usize;
            for k in 0..=n {
                let f = k as f64 / n as f64;
                let p = (a.x + f * (b.x - a.x), a.y + f * (b.y - a.y));
                visit(scene.map.at_m(p.0, p.1), len / (n + 1) as f64, p);
            }
        }
    }
}

#[test]
fn scenes_have_people() {
    for s in scenes() {
        assert!(
            s.tracks.len() > 100,
            "{}: {} tracks",
            s.name,
            s.tracks.len()
        );
        assert!(s.stats.places >= 4, "{}: {:?}", s.name, s.stats);
    }
}

#[test]
fn paths_never_cross_buildings_or_obstacles() {
    for s in scenes() {
        let (wm, hm) = (
            s.map.width as f64 * s.map.m_per_px,
            s.map.height as f64 * s.map.m_per_px,
        );
        let mut points = 0usize;
        walked(s, 0.02, |surface, _, p| {
            points += 1;
            assert!(
                p.0 >= 0.0 && p.1 >= 0.0 && p.0 < wm && p.1 < hm,
                "{p:?} off the map"
            );
            assert!(
                surface.is_passable(),
                "{}: a path crosses {surface:?} at {p:?}",
                s.name
            );
        });
        assert!(points > 10_000);
    }
}

#[test]
fn most_walking_happens_on_pedestrian_areas() {
    let (mut on, mut all) = (0.0, 0.0);
    for s in scenes() {
        walked(s, 0.1, |surface, m, _| {
            all += m;
            if matches!(
                surface,
                Surface::PedestrianRoad
                    | Surface::IntersectionZone
                    | Surface::Stairs
                    | Surface::SittingArea
                    | Surface::Entrance
            ) {
                on += m;
            }
        });
    }
    assert!(
        on / all > 0.75,
        "only {:.2} of the distance on pedestrian areas",
        on / all
    );
}

#[test]
fn roads_are_crossed_mostly_at_intersection_zones() {
    let (mut zone_m, mut road_m, mut zone_px, mut road_px) = (0.0, 0.0, 0usize, 0usize);
    for s in scenes() {
        zone_px += s.map.count(Surface::IntersectionZone);
        road_px += s.map.count(Surface::VehicleRoad);
        walked(s, 0.1, |surface, m, _| match surface {
            Surface::IntersectionZone => zone_m += m,
            Surface::VehicleRoad => road_m += m,
            _ => {}
        });
    }
    assert!(zone_px > 0 && road_px > 0);
    let density = (zone_m / zone_px as f64) / (road_m / road_px as f64).max(1e-9);
    assert!(
        zone_m > road_m && density > 8.0,
        "crossings {zone_m:.0} m vs carriageway {road_m:.0} m; per-area ratio {density:.1}"
    );
}

#[test]
fn stops_lie_at_sitting_areas_and_entrances() {
    let opts = PriorOptions {
        smoothing: PriorSmoothing::NONE,
        ..PriorOptions::default()
    };
    let (mut near, mut total) = (0.0f64, 0.0f64);
    for s in scenes() {
        let m = &s.map;
        let spec = GridSpec {
            width: (m.width as f64 * m.m_per_px / 0.4) as usize,
            height: (m.height as f64 * m.m_per_px / 0.4) as usize,
            cell_m: 0.4,
        };
        let p = build_priors(&s.tracks, &spec, &opts);
        let stops: &Grid = &p.stops;
        for row in 0..spec.height {
            for col in 0..spec.width {
                let v = stops.get(col, row) as f64;
                if v <= 0.0 {
                    continue;
                }
                total += v;
                let (cx, cy) = ((col as f64 + 0.5) * 0.4, (row as f64 + 0.5) * 0.4);
                let r = 1.2;
                let mut hit = false;
                let mut y = cy - r;
                while y <= cy + r && !hit {
                    let mut x = cx - r;
                    while x <= cx + r && !hit {
                        hit = matches!(m.at_m(x, y), Surface::SittingArea | Surface::Entrance);
                        x += 0.1;
                    }
                    y += 0.1;
                }
                if hit {
                    near += v;
                }
            }
        }
    }
    assert!(total > 0.0, "nobody stopped");
    assert!(
        near / total > 0.85,
        "only {:.2} of the stops are at sitting areas or entrances",
        near / total
    );
}

#[test]
fn people_are_slower_on_stairs() {
    let (mut stairs, mut paved) = ((0.0, 0usize), (0.0, 0usize));
    for s in scenes() {
        for t in &s.tracks.tracks {
            for w in t.samples.windows(2) {
                let v = (w[1].x - w[0].x).hypot(w[1].y - w[0].y) / (w[1].t - w[0].t);
                if v < 0.3 {
                    continue; // standing
                }
                match s.map.at_m((w[0].x + w[1].x) / 2.0, (w[0].y + w[1].y) / 2.0) {
                    Surface::Stairs => {
                        stairs.0 += v;
                        stairs.1 += 1;
                    }
                    Surface::PedestrianRoad => {
                        paved.0 += v;
                        paved.1 += 1;
                    }
                    _ => {}
                }
            }
        }
    }
    assert!(stairs.1 >= 30, "too few steps on stairs: {}", stairs.1);
    let (vs, vp) = (stairs.0 / stairs.1 as f64, paved.0 / paved.1 as f64);
    assert!(vs < 0.8 * vp, "stairs {vs:.2} m/s vs paving {vp:.2} m/s");
}

#[test]
fn same_seed_gives_byte_identical_files() {
    let mut cfg = small_config(5);
    cfg.scenes = 2;
    cfg.width_m = 32.0;
    cfg.height_m = 32.0;
    cfg.behaviour.duration_s = 40.0;
    let tmp = tempfile::tempdir().unwrap();
    let (a, b, c) = (
        tmp.path().join("a"),
        tmp.path().join("b"),
        tmp.path().join("c"),
    );
    write_simulation(&cfg, &a, &|_| {}).unwrap();
    write_simulation(&cfg, &b, &|_| {}).unwrap();
    cfg.seed = 6;
    write_simulation(&cfg, &c, &|_| {}).unwrap();
    let files = |d: &Path| {
        let mut out = Vec::new();
        for scene in ["city-000", "city-001"] {
            for f in [MAP_FILE, SHADES_FILE, LABELMAP_FILE, ANNOTATIONS_FILE] {
                out.push(std::fs::read(d.join(scene).join(f)).unwrap());
            }
        }
        out.push(std::fs::read(d.join(SCALES_FILE)).unwrap());
        out
    };
    assert_eq!(files(&a), files(&b));
    assert_ne!(files(&a), files(&c));
    // Nothing but the outputs is left beside them.
    let left: Vec<_> = std::fs::read_dir(tmp.path()).unwrap().collect();
    assert_eq!(left.len(), 3);
}

#[test]
fn refuses_to_overwrite_a_folder_that_is_not_a_simulation() {
    let tmp = tempfile::tempdir().unwrap();
    std::fs::write(tmp.path().join("precious.txt"), "keep me").unwrap();
    let mut cfg = small_config(1);
    cfg.scenes = 1;
    cfg.width_m = 24.0;
    cfg.height_m = 24.0;
    let err = write_simulation(&cfg, tmp.path(), &|_| {}).unwrap_err();
    assert!(err.to_string().contains("not a simulation folder"), "{err}");
    assert!(tmp.path().join("precious.txt").exists());
    cfg.width_m = 5.0;
    let err = write_simulation(&cfg, &tmp.path().join("x"), &|_| {}).unwrap_err();
    assert!(err.to_string().contains("at least 20 m"), "{err}");
}

#[test]
fn simulated_files_import_through_the_map_importer() {
    let mut cfg = small_config(3);
    cfg.scenes = 1;
    cfg.width_m = 40.0;
    cfg.height_m = 30.0;
    cfg.behaviour.duration_s = 120.0;
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("sim");
    let manifest = write_simulation(&cfg, &dir, &|_| {}).unwrap();
    let scenes = import_simulation(&dir, &ImportOptions::default()).unwrap();
    assert_eq!(scenes.len(), 1);
    let s = &scenes[0];
    assert_eq!((s.meta.width, s.meta.height), (100, 75));
    assert_eq!(s.meta.class_set.len(), 13);
    // Exclusive channels partition every cell.
    let n = s.meta.class_set.exclusive_count();
    for i in 0..s.meta.width * s.meta.height {
        let sum: f32 = (0..n).map(|c| s.semantics.channel(c)[i]).sum();
        assert!((sum - 1.0).abs() < 1e-4, "cell {i}: {sum}");
    }
    let occ = s.occupancy.as_ref().unwrap();
    assert!((occ.sum() - 1.0).abs() < 1e-4);
    // Pixel rounding of the annotations moves a track by at most 1.3 cm.
    let direct = simulate_scene(&cfg, 0);
    assert_eq!(s.meta.track_count, Some(direct.tracks.len()));
    assert_eq!(manifest.scenes[0].tracks, direct.tracks.len());
    let tracks = crate::tracks::read_sdd_annotations(
        &dir.join("city-000").join(ANNOTATIONS_FILE),
        &crate::tracks::SddOptions::pedestrians(cfg.video_m_per_px),
    )
    .unwrap();
    for (a, b) in tracks.tracks.iter().zip(&direct.tracks.tracks) {
        for (p, q) in a.samples.iter().zip(&b.samples) {
            assert!((p.x - q.x).abs() <= 0.0126 && (p.y - q.y).abs() <= 0.0126);
            assert!((p.t - q.t).abs() < 1e-9);
        }
    }
}

/// Importing straight into a dataset, the semantics written band by band,
/// gives the files of the in-memory import byte for byte; an import that
/// fails leaves nothing behind.
#[test]
fn streamed_import_writes_the_in_memory_import_files() {
    let mut cfg = small_config(5);
    cfg.scenes = 2;
    cfg.width_m = 30.0;
    // 120 m: 300 rows of cells, two bands of the rasteriser.
    cfg.height_m = 120.0;
    cfg.behaviour.duration_s = 60.0;
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("sim");
    write_simulation(&cfg, &dir, &|_| {}).unwrap();
    let opts = ImportOptions::default();
    let memory = tmp.path().join("memory");
    let mut w = DatasetWriter::create(&memory).unwrap();
    for scene in import_simulation(&dir, &opts).unwrap() {
        assert!(scene.meta.height > crate::semantics::RASTER_BAND);
        w.add(&scene).unwrap();
    }
    w.commit().unwrap();
    let streamed = tmp.path().join("streamed");
    let mut w = DatasetWriter::create(&streamed).unwrap();
    let metas = import_simulation_into(&dir, &opts, &mut w).unwrap();
    assert_eq!(metas.len(), 2);
    assert!(metas.iter().all(|m| m.track_count.is_some()));
    w.commit().unwrap();
    for m in &metas {
        for file in [
            "scene.toml",
            "semantics.npy",
            "occupancy.npy",
            "dwell.npy",
            "stops.npy",
            "speed.npy",
            "reference.png",
        ] {
            let a = std::fs::read(memory.join(&m.name).join(file)).unwrap();
            let b = std::fs::read(streamed.join(&m.name).join(file)).unwrap();
            assert!(a == b, "{}/{file} differs", m.name);
        }
    }
    // A scene whose map is gone: the error names it, nothing is committed.
    std::fs::remove_file(dir.join("city-001").join(MAP_FILE)).unwrap();
    let failed = tmp.path().join("failed");
    let mut w = DatasetWriter::create(&failed).unwrap();
    let err = import_simulation_into(&dir, &opts, &mut w).unwrap_err();
    assert!(err.to_string().contains("city-001"), "{err}");
    drop(w);
    assert!(!failed.exists(), "the dataset directory it made is gone");
}
