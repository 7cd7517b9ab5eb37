//! Shared helpers of the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;

use semapp_core::dataset::{Provenance, Scene, SceneMeta};
use semapp_core::grid::{Grid, Layers};
use semapp_core::semantics::ClassSet;

/// The real SDD material in `../shared/data` beside the checkout (or
/// `$SEMAPP_SHARED_DATA`); `None`, with a message saying why the test is
/// skipped, when it is absent.
pub fn shared_data(test: &str) -> Option<PathBuf> {
    let dir = std::env::var_os("SEMAPP_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"));
    if dir.join("sdd-semapp2").is_dir() {
        Some(dir)
    } else {
        // Written to the stderr handle directly: libtest captures eprintln!,
        // and a skip must be visible even when the test passes.
        use std::io::Write;
        let _ = writeln!(
            std::io::stderr(),
            "SKIPPED {test}: real data not found at {} (set SEMAPP_SHARED_DATA to its folder)",
            dir.display()
        );
        None
    }
}

/// Pearson correlation of two equally long slices.
pub fn pearson(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    let n = a.len() as f64;
    let ma = a.iter().map(|&v| v as f64).sum::<f64>() / n;
    let mb = b.iter().map(|&v| v as f64).sum::<f64>() / n;
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (&x, &y) in a.iter().zip(b) {
        let (dx, dy) = (x as f64 - ma, y as f64 - mb);
        sab += dx * dy;
        saa += dx * dx;
        sbb += dy * dy;
    }
    sab / (saa * sbb).sqrt()
}

/// Pavement stripes on terrain; people walk on the pavement.
pub fn stripes(name: &str, offset: usize) -> Scene {
    let set = ClassSet::ynet5();
    let (w, h) = (32, 32);
    let mut sem = Layers::zeros(set.len(), w, h);
    let mut occ = Grid::zeros(w, h);
    for r in 0..h {
        for c in 0..w {
            let pave = (c + offset) % 10 < 3 || (r + offset) % 12 < 2;
            let ch = if pave { 0 } else { 3 };
            sem.channel_mut(ch)[r * w + c] = 1.0;
            if pave {
                occ.set(c, r, 1.0);
            }
        }
    }
    occ.normalize_sum();
    Scene {
        meta: SceneMeta {
            name: name.into(),
            cell_m: 0.4,
            width: w,
            height: h,
            track_count: None,
            class_set: set,
            provenance: Provenance::default(),
        },
        semantics: sem,
        occupancy: Some(occ),
        dwell: None,
        stops: None,
        speed: None,
        reference: None,
    }
}

/// [`stripes`] with stops only where a vertical path crosses a horizontal one.
pub fn stripes_with_stops(name: &str, offset: usize) -> Scene {
    let mut s = stripes(name, offset);
    let (w, h) = (s.meta.width, s.meta.height);
    let mut stops = Grid::zeros(w, h);
    for r in 0..h {
        for c in 0..w {
            if (c + offset) % 10 < 3 && (r + offset) % 12 < 2 {
                stops.set(c, r, 1.0);
            }
        }
    }
    stops.normalize_sum();
    s.stops = Some(stops);
    s
}
