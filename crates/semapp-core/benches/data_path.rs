//! Speed of the data path: `cargo bench -p semapp-core --bench data_path`.
//!
//! Prints the median of repeated runs after a warm-up for
//! - importing all 13-class semapp2 maps (needs ../shared/data; skipped without),
//! - parsing SDD annotations (the real 4 MB gates/video2 file when present, and
//!   always a generated 4 MB file of the same format),
//! - building the ground-truth grids from those tracks,
//! - the exact spatial EMD (Manhattan) on a 100x200-cell map.

use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use semapp_core::grid::Grid;
use semapp_core::import::{import_semapp2, ImportOptions};
use semapp_core::metrics::{spatial_emd, GroundDistance};
use semapp_core::priors::{build_priors, GridSpec, PriorOptions};
use semapp_core::tracks::{read_sdd_annotations, SddOptions};

fn median_time(runs: usize, mut f: impl FnMut()) -> Duration {
    f(); // warm-up (page cache, allocator)
    let mut times: Vec<Duration> = (0..runs)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed()
        })
        .collect();
    times.sort();
    times[runs / 2]
}

fn shared_data() -> Option<PathBuf> {
    let dir = std::env::var_os("SEMAPP_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"));
    dir.join("sdd-semapp2").is_dir().then_some(dir)
}

/// A synthetic SDD annotation file of about `bytes` bytes: 200 walkers at 30 fps.
fn synthetic_annotations(bytes: usize) -> tempfile::NamedTempFile {
    let mut f = tempfile::NamedTempFile::new().expect("temp file");
    let mut w = std::io::BufWriter::new(f.as_file_mut());
    let mut written = 0usize;
    let mut frame = 0u64;
    while written < bytes {
        for id in 0..200u64 {
            let x = (id * 37 + frame / 3) % 1400;
            let y = (id * 91 + frame / 5) % 1900;
            let line = format!(
                "{id} {} {} {} {} {frame} 0 {} 0 \"Pedestrian\"\n",
                x,
                y,
                x + 30,
                y + 40,
                (frame / 7) % 2
            );
            written += line.len();
            w.write_all(line.as_bytes()).expect("write");
        }
        frame += 1;
    }
    drop(w);
    f
}

fn blob_map(w: usize, h: usize, centres: &[(f64, f64, f64)]) -> Vec<f32> {
    let mut v = vec![0f32; w * h];
    for r in 0..h {
        for c in 0..w {
            let mut s = 0.0;
            for &(cx, cy, sd) in centres {
                let d2 = (c as f64 - cx).powi(2) + (r as f64 - cy).powi(2);
                s += (-d2 / (2.0 * sd * sd)).exp();
            }
            v[r * w + c] = s as f32;
        }
    }
    v
}

fn main() {
    println!(
        "semapp data-path benchmarks ({} threads available)",
        std::thread::available_parallelism().map_or(1, |n| n.get())
    );
    if let Some(data) = shared_data() {
        let root = data.join("sdd-semapp2");
        let t = median_time(3, || {
            let scenes = import_semapp2(
                &root.join("maps/12semantics"),
                &root.join("scales.csv"),
                &ImportOptions::default(),
                &|_, _| {},
            )
            .expect("import");
            assert_eq!(scenes.len(), 16);
        });
        println!(
            "import 16 13-class semapp2 maps (in memory):  {:>8.3} s",
            t.as_secs_f64()
        );
        let real = data.join("sdd-opentraj/SDD/gates/video2/annotations.txt");
        let size = std::fs::metadata(&real).map(|m| m.len()).unwrap_or(0) as f64;
        let t = median_time(5, || {
            read_sdd_annotations(&real, &SddOptions::pedestrians(0.0373)).expect("parse");
        });
        println!(
            "parse gates/video2 annotations ({:.1} MB):     {:>8.1} MB/s",
            size / 1e6,
            size / 1e6 / t.as_secs_f64()
        );
    } else {
        println!("(real-data benchmarks skipped: ../shared/data not found)");
    }
    let synth = synthetic_annotations(4 << 20);
    let size = std::fs::metadata(synth.path())
        .map(|m| m.len())
        .unwrap_or(0) as f64;
    let all = SddOptions {
        labels: vec![],
        ..SddOptions::pedestrians(0.04)
    };
    let t = median_time(5, || {
        read_sdd_annotations(synth.path(), &all).expect("parse");
    });
    println!(
        "parse synthetic annotations ({:.1} MB):        {:>8.1} MB/s",
        size / 1e6,
        size / 1e6 / t.as_secs_f64()
    );
    let tracks = read_sdd_annotations(synth.path(), &all).expect("parse");
    let spec = GridSpec {
        width: 150,
        height: 200,
        cell_m: 0.4,
    };
    let t = median_time(5, || {
        build_priors(&tracks, &spec, &PriorOptions::default());
    });
    println!(
        "ground truth from {} samples (150x200 cells): {:>8.3} s",
        tracks.sample_count(),
        t.as_secs_f64()
    );
    let (w, h) = (200, 100);
    let p = blob_map(
        w,
        h,
        &[(30.0, 20.0, 8.0), (120.0, 70.0, 15.0), (170.0, 30.0, 5.0)],
    );
    let q = blob_map(
        w,
        h,
        &[(40.0, 25.0, 10.0), (110.0, 60.0, 12.0), (180.0, 80.0, 9.0)],
    );
    let (pg, qg) = (
        Grid::from_vec(w, h, p).expect("grid"),
        Grid::from_vec(w, h, q).expect("grid"),
    );
    let t = median_time(5, || {
        spatial_emd(pg.data(), qg.data(), w, h, 0.4, GroundDistance::Manhattan).expect("emd");
    });
    println!(
        "exact spatial EMD, 100x200 cells (Manhattan):  {:>8.3} s",
        t.as_secs_f64()
    );
}
