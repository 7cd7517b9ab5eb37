//! Pictures: semantic maps in legend colours and grids as heat maps,
//! optionally over the scene's reference image.

use std::path::{Path, PathBuf};

use image::{Rgb, RgbImage};

use crate::dataset::Scene;
use crate::grid::{Grid, Layers};
use crate::semantics::{ChannelKind, ClassSet};

#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error("{path}: cannot write image: {source}")]
    Image {
        path: PathBuf,
        source: image::ImageError,
    },
    #[error(transparent)]
    Io(#[from] crate::io::IoError),
}

/// Control points of the "inferno" colour map (matplotlib), interpolated
/// linearly: perceptually ordered and readable in grey-scale print.
const INFERNO: [[f32; 3]; 9] = [
    [0.0, 0.0, 4.0],
    [31.0, 12.0, 72.0],
    [85.0, 15.0, 109.0],
    [136.0, 34.0, 106.0],
    [186.0, 54.0, 85.0],
    [227.0, 89.0, 51.0],
    [249.0, 140.0, 10.0],
    [249.0, 201.0, 50.0],
    [252.0, 255.0, 164.0],
];

/// Colour of `v` in [0, 1] on the inferno map.
pub fn inferno(v: f32) -> [u8; 3] {
    let v = v.clamp(0.0, 1.0) * (INFERNO.len() - 1) as f32;
    let i = (v.floor() as usize).min(INFERNO.len() - 2);
    let f = v - i as f32;
    let (a, b) = (INFERNO[i], INFERNO[i + 1]);
    [0, 1, 2].map(|k| (a[k] + f * (b[k] - a[k])).round() as u8)
}

/// Semantic channels in legend colours: each cell mixes the colours of its
/// classes by area fraction; overlays darken towards their colour by coverage.
pub fn render_semantics(layers: &Layers, set: &ClassSet, px_per_cell: u32) -> RgbImage {
    let (w, h) = (layers.width(), layers.height());
    let n = w * h;
    let mut cells = vec![[0f32; 3]; n];
    for (c, ch) in set.channels.iter().enumerate() {
        if ch.kind != ChannelKind::Exclusive {
            continue;
        }
        let data = layers.channel(c);
        for (cell, &f) in cells.iter_mut().zip(data) {
            for (v, &col) in cell.iter_mut().zip(&ch.color) {
                *v += f * col as f32;
            }
        }
    }
    for (c, ch) in set.channels.iter().enumerate() {
        if ch.kind != ChannelKind::Overlay {
            continue;
        }
        for (cell, &f) in cells.iter_mut().zip(layers.channel(c)) {
            let a = 0.45 * f.clamp(0.0, 1.0);
            for (v, &col) in cell.iter_mut().zip(&ch.color) {
                *v = *v * (1.0 - a) + a * col as f32;
            }
        }
    }
    upscale(w, h, px_per_cell, |cell| {
        cells[cell].map(|v| v.round().clamp(0.0, 255.0) as u8)
    })
}

fn upscale(w: usize, h: usize, px: u32, colour: impl Fn(usize) -> [u8; 3]) -> RgbImage {
    let px = px.max(1);
    let mut img = RgbImage::new(w as u32 * px, h as u32 * px);
    for (x, y, p) in img.enumerate_pixels_mut() {
        let cell = (y / px) as usize * w + (x / px) as usize;
        *p = Rgb(colour(cell));
    }
    img
}

/// A grid as a heat map scaled by its maximum. Over a reference image
/// (same extent, any size), the heat is blended in proportion to the value
/// so that the scene stays visible where the grid is empty.
pub fn render_heatmap(grid: &Grid, px_per_cell: u32, reference: Option<&RgbImage>) -> RgbImage {
    let max = grid.max();
    let scale = if max > 0.0 { 1.0 / max } else { 0.0 };
    let (w, h) = (grid.width(), grid.height());
    let heat = upscale(w, h, px_per_cell, |cell| inferno(grid.data()[cell] * scale));
    let Some(reference) = reference else {
        return heat;
    };
    let bg = image::imageops::resize(
        reference,
        heat.width(),
        heat.height(),
        image::imageops::FilterType::Triangle,
    );
    let px = px_per_cell.max(1);
    let mut out = heat;
    for (x, y, p) in out.enumerate_pixels_mut() {
        let cell = (y / px) as usize * w + (x / px) as usize;
        let a = (grid.data()[cell] * scale).clamp(0.0, 1.0).sqrt();
        let b = bg.get_pixel(x, y).0;
        let grey = 0.299 * b[0] as f32 + 0.587 * b[1] as f32 + 0.114 * b[2] as f32;
        for k in 0..3 {
            p.0[k] = (a * p.0[k] as f32 + (1.0 - a) * grey).round() as u8;
        }
    }
    out
}

/// The paper's comparison picture: ground truth in blue, prediction in red,
/// each scaled by its own maximum (overlap shows as magenta).
pub fn render_comparison(truth: &Grid, prediction: &Grid, px_per_cell: u32) -> RgbImage {
    let (mt, mp) = (
        truth.max().max(f32::MIN_POSITIVE),
        prediction.max().max(f32::MIN_POSITIVE),
    );
    upscale(truth.width(), truth.height(), px_per_cell, |cell| {
        let t = (truth.data()[cell] / mt).clamp(0.0, 1.0);
        let p = (prediction.data()[cell] / mp).clamp(0.0, 1.0);
        [(255.0 * p) as u8, 0, (255.0 * t) as u8]
    })
}

fn save(img: &RgbImage, path: &Path) -> Result<(), RenderError> {
    img.save(path).map_err(|source| RenderError::Image {
        path: path.to_owned(),
        source,
    })
}

/// Writes `<scene>_semantics.png` and `<scene>_<grid>.png` for every ground-truth
/// grid of the scene into `dir`; returns the files written.
pub fn render_scene(
    scene: &Scene,
    dir: &Path,
    px_per_cell: u32,
) -> Result<Vec<PathBuf>, RenderError> {
    crate::io::create_dir_all(dir)?;
    let name = &scene.meta.name;
    let mut written = Vec::new();
    let p = dir.join(format!("{name}_semantics.png"));
    save(
        &render_semantics(&scene.semantics, &scene.meta.class_set, px_per_cell),
        &p,
    )?;
    written.push(p);
    if let Some(r) = &scene.reference {
        let p = dir.join(format!("{name}_reference.png"));
        save(r, &p)?;
        written.push(p);
    }
    for (grid_name, grid) in scene.grids() {
        if let Some(g) = grid {
            let p = dir.join(format!("{name}_{grid_name}.png"));
            save(
                &render_heatmap(g, px_per_cell, scene.reference.as_ref()),
                &p,
            )?;
            written.push(p);
        }
    }
    Ok(written)
}

/// Training and validation loss per epoch (`train[i]`, `val[i]`) as a line
/// plot (log scale, train in orange, validation in blue) with a light grid
/// at each decade.
pub fn render_loss_curve(train: &[f64], val: &[f64], width: u32, height: u32) -> RgbImage {
    let mut img = RgbImage::from_pixel(width, height, Rgb([255, 255, 255]));
    let (l, r, t, b) = (40u32, 10u32, 10u32, 30u32);
    let (pw, ph) = (width - l - r, height - t - b);
    let values: Vec<f64> = (train.iter().chain(val))
        .copied()
        .filter(|v| v.is_finite() && *v > 0.0)
        .collect();
    // Axes.
    for x in l..l + pw {
        img.put_pixel(x, t + ph, Rgb([0, 0, 0]));
    }
    for y in t..=t + ph {
        img.put_pixel(l, y, Rgb([0, 0, 0]));
    }
    if values.is_empty() {
        return img;
    }
    let lo = values
        .iter()
        .copied()
        .fold(f64::INFINITY, f64::min)
        .log10()
        .floor();
    let hi = values
        .iter()
        .copied()
        .fold(0.0, f64::max)
        .log10()
        .ceil()
        .max(lo + 1.0);
    let to_y = |v: f64| t + ph - (((v.log10() - lo) / (hi - lo)) * ph as f64).round() as u32;
    let n = train.len().max(val.len()).max(2) - 1;
    let to_x = |i: usize| l + ((i as f64 / n as f64) * (pw - 1) as f64).round() as u32;
    let mut decade = lo;
    while decade <= hi {
        let y = to_y(10f64.powf(decade)).min(t + ph);
        for x in (l + 1..l + pw).step_by(3) {
            img.put_pixel(x, y, Rgb([200, 200, 200]));
        }
        decade += 1.0;
    }
    let mut line = |vals: &[f64], colour: [u8; 3]| {
        for i in 1..vals.len() {
            let (x0, x1) = (to_x(i - 1) as f64, to_x(i) as f64);
            let (y0, y1) = (to_y(vals[i - 1]) as f64, to_y(vals[i]) as f64);
            let steps = ((x1 - x0).abs().max((y1 - y0).abs()) as usize).max(1);
            for s in 0..=steps {
                let f = s as f64 / steps as f64;
                let (x, y) = ((x0 + f * (x1 - x0)) as u32, (y0 + f * (y1 - y0)) as u32);
                for (dx, dy) in [(0, 0), (1, 0), (0, 1)] {
                    if x + dx < width && y + dy < height {
                        img.put_pixel(x + dx, y + dy, Rgb(colour));
                    }
                }
            }
        }
        if vals.len() == 1 {
            img.put_pixel(to_x(0), to_y(vals[0]), Rgb(colour));
        }
    };
    let train: Vec<f64> = train.iter().map(|v| v.max(1e-30)).collect();
    let val: Vec<f64> = val.iter().map(|v| v.max(1e-30)).collect();
    line(&train, [230, 120, 20]);
    line(&val, [30, 90, 200]);
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inferno_ends_and_monotone_brightness() {
        assert_eq!(inferno(0.0), [0, 0, 4]);
        assert_eq!(inferno(1.0), [252, 255, 164]);
        let lum = |c: [u8; 3]| c[0] as u32 + c[1] as u32 + c[2] as u32;
        let mut prev = 0;
        for k in 0..=20 {
            let l = lum(inferno(k as f32 / 20.0));
            assert!(l >= prev);
            prev = l;
        }
    }

    #[test]
    fn semantics_render_in_legend_colours() {
        let set = ClassSet::ynet5();
        let mut l = Layers::zeros(5, 2, 1);
        l.channel_mut(0)[0] = 1.0;
        l.channel_mut(1)[1] = 1.0;
        let img = render_semantics(&l, &set, 2);
        assert_eq!(img.dimensions(), (4, 2));
        assert_eq!(img.get_pixel(0, 0).0, set.channels[0].color);
        assert_eq!(img.get_pixel(3, 1).0, set.channels[1].color);
    }
}
