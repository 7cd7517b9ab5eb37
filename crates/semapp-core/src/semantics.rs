//! Class sets, semantic-map loading and rasterising onto the cell grid.
//!
//! A semantic map arrives as a colour PNG with a CVAT "segmentation mask"
//! `labelmap.txt` legend (the semapp2 maps), or as an index PNG (Y-Net's
//! 5-class SDD masks). Either way it becomes [`Layers`]: one channel per class
//! holding the fraction of each cell that the class covers, plus
//! non-exclusive overlay channels (the "shaded area" of the 13-class maps).
//!
//! Classes that share a legend colour cannot be told apart in the PNG, so they
//! become one channel whose name joins theirs with `/`: the semapp2 legends
//! give "background" and "obstacle" both black, hence the channel
//! "background/obstacle". This is also why the paper counts 13 (not 14) labels
//! and 9 (not 10).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::grid::{axis_weights, cells_that_fit, Layers};

#[derive(Debug, thiserror::Error)]
pub enum SemanticsError {
    #[error(transparent)]
    Io(#[from] crate::io::IoError),
    #[error("{path}: cannot decode image: {source}")]
    Image {
        path: PathBuf,
        source: image::ImageError,
    },
    #[error("{path}:{line}: {message}")]
    LabelMapSyntax {
        path: PathBuf,
        line: usize,
        message: String,
    },
    #[error("{path}: labelmap defines no class")]
    EmptyLabelMap { path: PathBuf },
    #[error(
        "{path}: pixel (x={x}, y={y}) has colour ({r},{g},{b}), {distance:.1} RGB units from \
         every legend colour and every blend of two (tolerance {tolerance}); nearest class is \
         \"{nearest}\". Fix the map, raise the tolerance, or load it leniently to snap such \
         pixels to the nearest class"
    )]
    OffLegendColour {
        path: PathBuf,
        x: u32,
        y: u32,
        r: u8,
        g: u8,
        b: u8,
        distance: f32,
        tolerance: f32,
        nearest: String,
    },
    #[error("{path}: pixel (x={x}, y={y}) has class index {value}, outside {first}..={last}")]
    BadIndex {
        path: PathBuf,
        x: u32,
        y: u32,
        value: u8,
        first: u8,
        last: u8,
    },
    #[error("{path}: overlay is {ow}x{oh} pixels but the map is {mw}x{mh}")]
    OverlaySize {
        path: PathBuf,
        ow: u32,
        oh: u32,
        mw: u32,
        mh: u32,
    },
    #[error("class set \"{set}\" has no overlay channel \"{name}\"")]
    NoSuchOverlay { set: String, name: String },
    #[error("class set \"{set}\" is an index set; it cannot read colour maps")]
    NotAColourSet { set: String },
    #[error("class set \"{set}\" is a colour set; it cannot read index maps")]
    NotAnIndexSet { set: String },
    #[error("invalid cell size: {metres_per_pixel} m per pixel to {cell_m} m per cell")]
    BadScale { metres_per_pixel: f64, cell_m: f64 },
    #[error(
        "map of {width}x{height} pixels at {metres_per_pixel} m/px is smaller than one {cell_m} m cell"
    )]
    TooSmall {
        width: u32,
        height: u32,
        metres_per_pixel: f64,
        cell_m: f64,
    },
    #[error("unknown class set \"{0}\": use sdd13, sdd9, ynet5, or a path to a labelmap.txt")]
    UnknownClassSet(String),
}

type Result<T> = std::result::Result<T, SemanticsError>;

/// One entry of a CVAT labelmap: a class name and its colour.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LabelEntry {
    pub name: String,
    pub color: [u8; 3],
}

/// A parsed CVAT "segmentation mask" `labelmap.txt`
/// (`# label:color_rgb:parts:actions`, then lines `name:r,g,b::`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LabelMap {
    pub entries: Vec<LabelEntry>,
}

impl LabelMap {
    pub fn read(path: &Path) -> Result<Self> {
        let text = crate::io::read_to_string(path)?;
        Self::parse(&text, path)
    }

    /// Parses labelmap text; `path` only labels errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        let syntax = |line: usize, message: String| SemanticsError::LabelMapSyntax {
            path: path.to_owned(),
            line,
            message,
        };
        let mut entries = Vec::new();
        for (i, raw) in text.lines().enumerate() {
            let line = raw.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let mut fields = line.split(':');
            let name = fields.next().unwrap_or_default().trim();
            let color = fields
                .next()
                .ok_or_else(|| syntax(i + 1, format!("expected name:r,g,b::, got \"{line}\"")))?;
            if name.is_empty() {
                return Err(syntax(i + 1, "empty class name".into()));
            }
            let parts: Vec<&str> = color.split(',').map(str::trim).collect();
            if parts.len() != 3 {
                return Err(syntax(
                    i + 1,
                    format!("colour \"{color}\" of \"{name}\" is not r,g,b"),
                ));
            }
            let mut rgb = [0u8; 3];
            for (k, p) in parts.iter().enumerate() {
                rgb[k] = p.parse().map_err(|_| {
                    syntax(
                        i + 1,
                        format!("colour component \"{p}\" of \"{name}\" is not an integer 0-255"),
                    )
                })?;
            }
            if entries.iter().any(|e: &LabelEntry| e.name == name) {
                return Err(syntax(i + 1, format!("class \"{name}\" defined twice")));
            }
            entries.push(LabelEntry {
                name: name.to_owned(),
                color: rgb,
            });
        }
        if entries.is_empty() {
            return Err(SemanticsError::EmptyLabelMap {
                path: path.to_owned(),
            });
        }
        Ok(Self { entries })
    }
}

/// How a channel gets its value from the map files.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ChannelKind {
    /// Exactly one exclusive class per pixel (from the colour or index map).
    Exclusive,
    /// An extra layer that may overlap any class (coverage from a separate PNG's alpha).
    Overlay,
}

/// One input channel of the models.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Channel {
    pub name: String,
    /// Legend colour, also used when rendering.
    pub color: [u8; 3],
    pub kind: ChannelKind,
}

/// How the exclusive classes are encoded in the map image.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "type")]
pub enum MapEncoding {
    /// One legend colour per exclusive channel (RGB or RGBA PNG).
    Colour,
    /// Single-channel PNG whose value `first + i` is exclusive channel `i`.
    Index { first: u8 },
}

/// An ordered set of channels: exclusive classes first, overlays after.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ClassSet {
    pub name: String,
    pub encoding: MapEncoding,
    pub channels: Vec<Channel>,
}

/// The 14-entry semapp2 legend of the 13-class maps (`maps/12semantics/labelmap.txt`).
const SDD13_LEGEND: &[(&str, [u8; 3])] = &[
    ("background", [0, 0, 0]),
    ("bicycle road", [255, 204, 51]),
    ("building", [189, 189, 189]),
    ("entrance", [255, 255, 255]),
    ("grass", [61, 245, 61]),
    ("obstacle", [0, 0, 0]),
    ("parking", [255, 0, 204]),
    ("pedestrian road", [42, 125, 209]),
    ("tree", [9, 117, 45]),
    ("vehicle road", [250, 50, 83]),
    ("sitting area", [0, 255, 200]),
    ("stairs", [255, 145, 0]),
    ("intersection zone", [151, 77, 255]),
    ("shaded area", [86, 50, 0]),
];

/// Name of the 13-class maps' overlay channel, read from `*_shades.png`.
pub const SHADED_AREA: &str = "shaded area";

impl ClassSet {
    /// Builds a colour class set from a labelmap. Entries named in `overlays`
    /// become overlay channels; entries sharing a colour merge into one channel.
    pub fn from_labelmap(name: &str, labelmap: &LabelMap, overlays: &[&str]) -> Self {
        let mut channels: Vec<Channel> = Vec::new();
        let mut overlay_channels = Vec::new();
        for e in &labelmap.entries {
            if overlays.contains(&e.name.as_str()) {
                overlay_channels.push(Channel {
                    name: e.name.clone(),
                    color: e.color,
                    kind: ChannelKind::Overlay,
                });
            } else if let Some(c) = channels.iter_mut().find(|c| c.color == e.color) {
                c.name = format!("{}/{}", c.name, e.name);
            } else {
                channels.push(Channel {
                    name: e.name.clone(),
                    color: e.color,
                    kind: ChannelKind::Exclusive,
                });
            }
        }
        channels.extend(overlay_channels);
        Self {
            name: name.to_owned(),
            encoding: MapEncoding::Colour,
            channels,
        }
    }

    fn from_legend(name: &str, legend: &[(&str, [u8; 3])], overlays: &[&str]) -> Self {
        let lm = LabelMap {
            entries: legend
                .iter()
                .map(|&(n, c)| LabelEntry {
                    name: n.to_owned(),
                    color: c,
                })
                .collect(),
        };
        Self::from_labelmap(name, &lm, overlays)
    }

    /// The paper's 13 classes: 12 exclusive colours plus the "shaded area" overlay.
    pub fn sdd13() -> Self {
        Self::from_legend("sdd13", SDD13_LEGEND, &[SHADED_AREA])
    }

    /// Rudenko et al.'s 9 classes (`maps/semantics/labelmap.txt`): the first ten legend entries.
    pub fn sdd9() -> Self {
        Self::from_legend("sdd9", &SDD13_LEGEND[..10], &[])
    }

    /// Y-Net's 5-class SDD masks (index PNG, values 1-5).
    pub fn ynet5() -> Self {
        let classes: [(&str, [u8; 3]); 5] = [
            ("pavement", [42, 125, 209]),
            ("road", [250, 50, 83]),
            ("structure", [189, 189, 189]),
            ("terrain", [61, 245, 61]),
            ("tree canopy", [9, 117, 45]),
        ];
        Self {
            name: "ynet5".into(),
            encoding: MapEncoding::Index { first: 1 },
            channels: classes
                .iter()
                .map(|&(n, c)| Channel {
                    name: n.into(),
                    color: c,
                    kind: ChannelKind::Exclusive,
                })
                .collect(),
        }
    }

    /// A built-in set by name, or a user labelmap file (with "shaded area" as overlay if listed).
    pub fn resolve(spec: &str) -> Result<Self> {
        match spec {
            "sdd13" | "13" => Ok(Self::sdd13()),
            "sdd9" | "9" => Ok(Self::sdd9()),
            "ynet5" | "5" => Ok(Self::ynet5()),
            path if Path::new(path).is_file() => {
                let lm = LabelMap::read(Path::new(path))?;
                let name = Path::new(path)
                    .parent()
                    .and_then(|p| p.file_name())
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_else(|| "custom".into());
                Ok(Self::from_labelmap(&name, &lm, &[SHADED_AREA]))
            }
            other => Err(SemanticsError::UnknownClassSet(other.into())),
        }
    }

    pub fn len(&self) -> usize {
        self.channels.len()
    }

    pub fn is_empty(&self) -> bool {
        self.channels.is_empty()
    }

    pub fn exclusive_count(&self) -> usize {
        self.channels
            .iter()
            .filter(|c| c.kind == ChannelKind::Exclusive)
            .count()
    }

    pub fn index_of(&self, name: &str) -> Option<usize> {
        self.channels.iter().position(|c| c.name == name)
    }

    /// Channels a pedestrian could stand on: every exclusive class except
    /// buildings, obstacles, trees, structure and background. Used by the
    /// uniform-prior baseline and sanity checks.
    pub fn walkable(&self) -> Vec<bool> {
        const BLOCKED: &[&str] = &[
            "background",
            "obstacle",
            "building",
            "tree",
            "structure",
            "tree canopy",
        ];
        self.channels
            .iter()
            .map(|c| {
                c.kind == ChannelKind::Exclusive
                    && !c.name.split('/').any(|part| BLOCKED.contains(&part))
            })
            .collect()
    }
}

/// How strictly colour pixels must match the legend.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColourTolerance {
    /// Largest allowed RGB distance from the nearest blend of two legend colours.
    pub max_distance: f32,
    /// Snap off-legend pixels anyway (counting them) instead of failing.
    pub lenient: bool,
}

impl Default for ColourTolerance {
    /// 40 RGB units: the semapp2 maps' anti-aliased edges lie within about 33
    /// units of a two-colour blend, genuine mistakes much farther.
    fn default() -> Self {
        Self {
            max_distance: 40.0,
            lenient: false,
        }
    }
}

/// A semantic map at its native pixel resolution: exclusive class index per
/// pixel, plus overlay coverage in [0, 1].
#[derive(Debug, Clone)]
pub struct PixelMap {
    pub width: u32,
    pub height: u32,
    /// Exclusive channel index of each pixel, row-major.
    pub classes: Vec<u8>,
    /// Overlay channel index and per-pixel coverage.
    pub overlays: Vec<(usize, Vec<f32>)>,
    /// Pixels that were off-legend and snapped (lenient mode only).
    pub snapped_off_legend: usize,
}

fn open_image(path: &Path) -> Result<image::DynamicImage> {
    image::ImageReader::open(path)
        .map_err(crate::io::at(path))?
        .with_guessed_format()
        .map_err(crate::io::at(path))?
        .decode()
        .map_err(|source| SemanticsError::Image {
            path: path.to_owned(),
            source,
        })
}

/// Distance from `c` to the segment between colours `a` and `b` in RGB space.
fn segment_distance(c: [f32; 3], a: [f32; 3], b: [f32; 3]) -> f32 {
    let ab = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
    let ac = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
    let len2 = ab[0] * ab[0] + ab[1] * ab[1] + ab[2] * ab[2];
    let t = if len2 > 0.0 {
        ((ac[0] * ab[0] + ac[1] * ab[1] + ac[2] * ab[2]) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let d = [ac[0] - t * ab[0], ac[1] - t * ab[1], ac[2] - t * ab[2]];
    (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
}

/// Snaps colours to the nearest legend colour and measures how far a colour
/// is from every two-colour blend (anti-aliasing produces exactly such blends).
struct ColourSnapper {
    legend: Vec<[f32; 3]>,
    cache: HashMap<[u8; 3], (u8, f32)>,
}

impl ColourSnapper {
    fn new(set: &ClassSet) -> Self {
        let legend = set
            .channels
            .iter()
            .filter(|c| c.kind == ChannelKind::Exclusive)
            .map(|c| c.color.map(f32::from))
            .collect();
        Self {
            legend,
            cache: HashMap::new(),
        }
    }

    /// (nearest channel, distance to the nearest blend of two legend colours).
    fn classify(&mut self, rgb: [u8; 3]) -> (u8, f32) {
        if let Some(&hit) = self.cache.get(&rgb) {
            return hit;
        }
        let c = rgb.map(f32::from);
        let mut best = (0u8, f32::INFINITY);
        for (i, l) in self.legend.iter().enumerate() {
            let d = segment_distance(c, *l, *l);
            if d < best.1 {
                best = (i as u8, d);
            }
        }
        let mut blend = best.1;
        for i in 0..self.legend.len() {
            for j in i + 1..self.legend.len() {
                blend = blend.min(segment_distance(c, self.legend[i], self.legend[j]));
            }
        }
        let hit = (best.0, blend);
        self.cache.insert(rgb, hit);
        hit
    }
}

/// Loads a colour semantic map, snapping every pixel to its nearest legend
/// colour. Alpha, where present, is ignored: the maps are fully opaque.
pub fn load_colour_map(path: &Path, set: &ClassSet, tol: ColourTolerance) -> Result<PixelMap> {
    if set.encoding != MapEncoding::Colour {
        return Err(SemanticsError::NotAColourSet {
            set: set.name.clone(),
        });
    }
    let img = open_image(path)?.into_rgb8();
    let (width, height) = img.dimensions();
    let mut snapper = ColourSnapper::new(set);
    let mut classes = Vec::with_capacity((width * height) as usize);
    let mut snapped = 0usize;
    let mut last: Option<([u8; 3], u8)> = None;
    for (i, px) in img.pixels().enumerate() {
        let rgb = px.0;
        // Runs of one colour are the common case: skip the hash lookup for them.
        if let Some((c, k)) = last {
            if c == rgb {
                classes.push(k);
                continue;
            }
        }
        let (k, dist) = snapper.classify(rgb);
        if dist > tol.max_distance {
            if !tol.lenient {
                let x = i as u32 % width;
                let y = i as u32 / width;
                return Err(SemanticsError::OffLegendColour {
                    path: path.to_owned(),
                    x,
                    y,
                    r: rgb[0],
                    g: rgb[1],
                    b: rgb[2],
                    distance: dist,
                    tolerance: tol.max_distance,
                    nearest: set.channels[k as usize].name.clone(),
                });
            }
            snapped += 1;
        }
        last = Some((rgb, k));
        classes.push(k);
    }
    Ok(PixelMap {
        width,
        height,
        classes,
        overlays: Vec::new(),
        snapped_off_legend: snapped,
    })
}

/// Loads an index semantic map (single channel; value `first + i` is channel `i`).
pub fn load_index_map(path: &Path, set: &ClassSet) -> Result<PixelMap> {
    let MapEncoding::Index { first } = set.encoding else {
        return Err(SemanticsError::NotAnIndexSet {
            set: set.name.clone(),
        });
    };
    let img = open_image(path)?.into_luma8();
    let (width, height) = img.dimensions();
    let n = set.exclusive_count() as u8;
    let last = first + n - 1;
    let mut classes = Vec::with_capacity((width * height) as usize);
    for (i, px) in img.pixels().enumerate() {
        let v = px.0[0];
        if v < first || v > last {
            return Err(SemanticsError::BadIndex {
                path: path.to_owned(),
                x: i as u32 % width,
                y: i as u32 / width,
                value: v,
                first,
                last,
            });
        }
        classes.push(v - first);
    }
    Ok(PixelMap {
        width,
        height,
        classes,
        overlays: Vec::new(),
        snapped_off_legend: 0,
    })
}

impl PixelMap {
    /// Adds an overlay channel from a PNG whose alpha is the coverage
    /// (the `*_shades.png` convention: overlay colour with alpha, transparent elsewhere).
    pub fn add_overlay(&mut self, set: &ClassSet, name: &str, path: &Path) -> Result<()> {
        let idx = set
            .index_of(name)
            .filter(|&i| set.channels[i].kind == ChannelKind::Overlay)
            .ok_or_else(|| SemanticsError::NoSuchOverlay {
                set: set.name.clone(),
                name: name.into(),
            })?;
        let img = open_image(path)?.into_rgba8();
        if img.dimensions() != (self.width, self.height) {
            return Err(SemanticsError::OverlaySize {
                path: path.to_owned(),
                ow: img.width(),
                oh: img.height(),
                mw: self.width,
                mh: self.height,
            });
        }
        let cover = img.pixels().map(|p| p.0[3] as f32 / 255.0).collect();
        self.overlays.push((idx, cover));
        Ok(())
    }

    /// Rasterises onto cells of `cell_m` metres: each channel holds the
    /// fraction of the cell's area covered by that class (area-weighted,
    /// never a nearest-neighbour pick). Overlay channels without a layer are 0.
    pub fn rasterize(&self, set: &ClassSet, metres_per_pixel: f64, cell_m: f64) -> Result<Layers> {
        let (ow, oh) = self.raster_size(metres_per_pixel, cell_m)?;
        let mut out = Layers::zeros(set.len(), ow, oh);
        self.rasterize_bands::<SemanticsError>(set, metres_per_pixel, cell_m, |o0, band| {
            for c in 0..band.channels() {
                out.channel_mut(c)[o0 * ow..o0 * ow + band.channel(c).len()]
                    .copy_from_slice(band.channel(c));
            }
            Ok(())
        })?;
        Ok(out)
    }

    /// The `(width, height)` in cells of [`PixelMap::rasterize`]'s output.
    pub fn raster_size(&self, metres_per_pixel: f64, cell_m: f64) -> Result<(usize, usize)> {
        if !(metres_per_pixel > 0.0 && cell_m > 0.0) {
            return Err(SemanticsError::BadScale {
                metres_per_pixel,
                cell_m,
            });
        }
        let ow = cells_that_fit(self.width as usize, metres_per_pixel, cell_m);
        let oh = cells_that_fit(self.height as usize, metres_per_pixel, cell_m);
        if ow == 0 || oh == 0 {
            return Err(SemanticsError::TooSmall {
                width: self.width,
                height: self.height,
                metres_per_pixel,
                cell_m,
            });
        }
        Ok((ow, oh))
    }

    /// [`PixelMap::rasterize`] a band of [`RASTER_BAND`] output rows at a
    /// time: `band(first_row, layers)` gets every channel of those rows
    /// (`[C, rows, W]`), top to bottom, so a map larger than memory can be
    /// written as it is rasterised. Memory is the input rows of one band.
    pub fn rasterize_bands<E: From<SemanticsError>>(
        &self,
        set: &ClassSet,
        metres_per_pixel: f64,
        cell_m: f64,
        mut band: impl FnMut(usize, &Layers) -> std::result::Result<(), E>,
    ) -> std::result::Result<(), E> {
        let (ow, oh) = self.raster_size(metres_per_pixel, cell_m)?;
        let (w, h) = (self.width as usize, self.height as usize);
        let ratio = cell_m / metres_per_pixel;
        let nc = set.len();
        let wx = axis_weights(w, ow, ratio);
        let wy = axis_weights(h, oh, ratio);
        for o0 in (0..oh).step_by(RASTER_BAND) {
            let o1 = (o0 + RASTER_BAND).min(oh);
            let mut out = Layers::zeros(nc, ow, o1 - o0);
            let rows = wy[o0..o1].iter().flatten().map(|&(r, _)| r);
            let (r0, r1) = rows.fold((usize::MAX, 0), |(a, b), r| (a.min(r), b.max(r + 1)));
            if r0 < r1 {
                // Horizontal pass straight from class indices: one scatter per
                // pixel instead of one pass per one-hot channel.
                let band_len = (r1 - r0) * ow;
                let mut tmp = vec![0f32; nc * band_len];
                for r in r0..r1 {
                    let row = &self.classes[r * w..(r + 1) * w];
                    for (k, weights) in wx.iter().enumerate() {
                        for &(i, wt) in weights {
                            tmp[row[i] as usize * band_len + (r - r0) * ow + k] += wt;
                        }
                    }
                }
                for c in 0..set.exclusive_count() {
                    vertical_pass(
                        &tmp[c * band_len..(c + 1) * band_len],
                        &wy[o0..o1],
                        r0,
                        ow,
                        out.channel_mut(c),
                    );
                }
                for (idx, cover) in &self.overlays {
                    // The same sums in the same order as `resample_area`.
                    let mut tmp = vec![0f32; band_len];
                    for r in r0..r1 {
                        let row = &cover[r * w..(r + 1) * w];
                        let t = &mut tmp[(r - r0) * ow..(r - r0 + 1) * ow];
                        for (o, weights) in t.iter_mut().zip(&wx) {
                            *o = weights.iter().map(|&(i, wt)| row[i] * wt).sum();
                        }
                    }
                    vertical_pass(&tmp, &wy[o0..o1], r0, ow, out.channel_mut(*idx));
                }
            }
            band(o0, &out)?;
        }
        Ok(())
    }
}

/// Output rows of a band from its horizontally resampled input rows
/// (`src`: rows `r0..` of width `ow`), with each output row's row weights.
fn vertical_pass(src: &[f32], wy: &[Vec<(usize, f32)>], r0: usize, ow: usize, dst: &mut [f32]) {
    for (orow, weights) in wy.iter().enumerate() {
        let d = &mut dst[orow * ow..(orow + 1) * ow];
        for &(r, wt) in weights {
            let r = r - r0;
            for (dv, sv) in d.iter_mut().zip(&src[r * ow..(r + 1) * ow]) {
                *dv += sv * wt;
            }
        }
    }
}

/// Output rows per band of [`PixelMap::rasterize_bands`].
pub const RASTER_BAND: usize = 256;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn labelmap_parses_cvat_format_and_merges_shared_colours() {
        let text = "# label:color_rgb:parts:actions\nbackground:0,0,0::\nroad:250,50,83::\nobstacle:0,0,0::\nshaded area:86,50,0::";
        let lm = LabelMap::parse(text, Path::new("lm.txt")).unwrap();
        assert_eq!(lm.entries.len(), 4);
        let set = ClassSet::from_labelmap("t", &lm, &[SHADED_AREA]);
        let names: Vec<_> = set.channels.iter().map(|c| c.name.as_str()).collect();
        assert_eq!(names, ["background/obstacle", "road", "shaded area"]);
        assert_eq!(set.channels[2].kind, ChannelKind::Overlay);
    }

    #[test]
    fn labelmap_errors_name_the_line() {
        let err = LabelMap::parse("a:1,2,3::\nb:1,2::", Path::new("x/labelmap.txt")).unwrap_err();
        let msg = err.to_string();
        assert!(msg.starts_with("x/labelmap.txt:2:"), "{msg}");
        let err = LabelMap::parse("a:1,2,300::", Path::new("l")).unwrap_err();
        assert!(err.to_string().contains("300"));
    }

    #[test]
    fn builtin_sets_have_paper_channel_counts() {
        assert_eq!(ClassSet::sdd13().len(), 13);
        assert_eq!(ClassSet::sdd13().exclusive_count(), 12);
        assert_eq!(ClassSet::sdd9().len(), 9);
        assert_eq!(ClassSet::ynet5().len(), 5);
        let w = ClassSet::sdd13().walkable();
        let set = ClassSet::sdd13();
        let walk: Vec<_> = set
            .channels
            .iter()
            .zip(&w)
            .filter(|(_, &w)| w)
            .map(|(c, _)| c.name.as_str())
            .collect();
        assert!(walk.contains(&"pedestrian road") && !walk.contains(&"building"));
        assert!(!walk.contains(&"background/obstacle"));
    }

    #[test]
    fn blends_of_two_legend_colours_are_accepted_others_rejected() {
        let mut s = ColourSnapper::new(&ClassSet::sdd13());
        // Half-way between grass (61,245,61) and pedestrian road (42,125,209).
        let (k, d) = s.classify([52, 185, 135]);
        assert!(d < 2.0, "{d}");
        assert!(k == 4 || k == 7);
        // Pure blue is far from every legend colour and every two-colour blend.
        let (_, d) = s.classify([0, 0, 255]);
        assert!(d > 40.0, "{d}");
    }

    #[test]
    fn rasterize_gives_area_fractions() {
        let set = ClassSet::ynet5();
        // 4x2 pixels, classes 0 0 1 1 / 0 2 1 1, cells of 2x2 pixels.
        let pm = PixelMap {
            width: 4,
            height: 2,
            classes: vec![0, 0, 1, 1, 0, 2, 1, 1],
            overlays: vec![],
            snapped_off_legend: 0,
        };
        let l = pm.rasterize(&set, 0.1, 0.2).unwrap();
        assert_eq!((l.width(), l.height()), (2, 1));
        assert_eq!(l.channel(0), &[0.75, 0.0]);
        assert_eq!(l.channel(1), &[0.0, 1.0]);
        assert_eq!(l.channel(2), &[0.25, 0.0]);
        // Exclusive fractions sum to 1 in every cell.
        for cell in 0..2 {
            let s: f32 = (0..5).map(|c| l.channel(c)[cell]).sum();
            assert!((s - 1.0).abs() < 1e-6);
        }
    }

    /// A map taller than one band of output rows: each cell's fractions are
    /// the area-weighted class counts of the pixels it covers, computed
    /// here cell by cell, and sum to 1.
    /// Bands come top to bottom and cover the map once; an overlay rasterised
    /// band by band is the whole-map area resampling of its coverage, exactly.
    #[test]
    fn overlay_bands_equal_the_whole_map_resampling() {
        let set = ClassSet::sdd13();
        let idx = set.index_of(SHADED_AREA).unwrap();
        let (w, h) = (7usize, 1500usize);
        let cover: Vec<f32> = (0..w * h).map(|i| ((i * 31) % 17) as f32 / 16.0).collect();
        let pm = PixelMap {
            width: w as u32,
            height: h as u32,
            classes: (0..w * h).map(|i| (i % 3) as u8).collect(),
            overlays: vec![(idx, cover.clone())],
            snapped_off_legend: 0,
        };
        let (mpp, cell) = (0.1, 0.3);
        let mut firsts = Vec::new();
        let mut rows = 0;
        pm.rasterize_bands::<SemanticsError>(&set, mpp, cell, |o0, band| {
            assert_eq!(o0, rows);
            assert_eq!(band.channels(), set.len());
            firsts.push(o0);
            rows += band.height();
            Ok(())
        })
        .unwrap();
        let whole = pm.rasterize(&set, mpp, cell).unwrap();
        assert_eq!(rows, whole.height());
        // 500 rows of cells: two bands.
        assert_eq!(firsts, [0, RASTER_BAND]);
        let g = crate::grid::resample_area(&cover, w, h, mpp, cell);
        assert_eq!(whole.channel(idx), g.data());
    }

    #[test]
    fn rasterize_in_bands_matches_cell_by_cell_fractions() {
        let set = ClassSet::ynet5();
        let (w, h) = (9usize, 1400usize);
        let classes: Vec<u8> = (0..w * h).map(|i| ((i * 7 + i / 13) % 4) as u8).collect();
        let pm = PixelMap {
            width: w as u32,
            height: h as u32,
            classes: classes.clone(),
            overlays: vec![],
            snapped_off_legend: 0,
        };
        // 2.5 pixels per cell: cells straddle pixels, and bands.
        let l = pm.rasterize(&set, 0.1, 0.25).unwrap();
        let (ow, oh) = (l.width(), l.height());
        assert!(oh > 256, "one band only: {oh} rows");
        let wx = axis_weights(w, ow, 2.5);
        let wy = axis_weights(h, oh, 2.5);
        for (orow, ys) in wy.iter().enumerate() {
            for (k, xs) in wx.iter().enumerate() {
                let mut want = [0f64; 5];
                for &(r, a) in ys {
                    for &(i, b) in xs {
                        want[classes[r * w + i] as usize] += a as f64 * b as f64;
                    }
                }
                let mut total = 0f32;
                for (c, want) in want.iter().enumerate() {
                    let got = l.channel(c)[orow * ow + k];
                    assert!(
                        (got as f64 - want).abs() < 1e-5,
                        "cell ({orow}, {k}) class {c}"
                    );
                    total += got;
                }
                assert!((total - 1.0).abs() < 1e-5);
            }
        }
    }
}
