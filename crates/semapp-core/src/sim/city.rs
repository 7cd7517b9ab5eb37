//! Procedural city maps in the 13 semapp2 classes.
//!
//! A map is drawn at a fine pixel size (default 0.1 m) so class borders fall
//! inside cells, as in hand-drawn maps: streets first (vehicle road, optional
//! bicycle lanes, sidewalks, zebra crossings continuing the sidewalks), then
//! every block left between them becomes buildings with entrances, a park, a
//! plaza or a parking lot, each with its own furniture.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// The exclusive classes of the 13-class maps, in legend order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
#[repr(u8)]
pub enum Surface {
    Background = 0,
    BicycleRoad,
    Building,
    Entrance,
    Grass,
    Obstacle,
    Parking,
    PedestrianRoad,
    Tree,
    VehicleRoad,
    SittingArea,
    Stairs,
    IntersectionZone,
}

impl Surface {
    pub const ALL: [Surface; 13] = [
        Surface::Background,
        Surface::BicycleRoad,
        Surface::Building,
        Surface::Entrance,
        Surface::Grass,
        Surface::Obstacle,
        Surface::Parking,
        Surface::PedestrianRoad,
        Surface::Tree,
        Surface::VehicleRoad,
        Surface::SittingArea,
        Surface::Stairs,
        Surface::IntersectionZone,
    ];

    /// The name in the semapp2 legend (`labelmap.txt`).
    pub fn legend_name(self) -> &'static str {
        match self {
            Surface::Background => "background",
            Surface::BicycleRoad => "bicycle road",
            Surface::Building => "building",
            Surface::Entrance => "entrance",
            Surface::Grass => "grass",
            Surface::Obstacle => "obstacle",
            Surface::Parking => "parking",
            Surface::PedestrianRoad => "pedestrian road",
            Surface::Tree => "tree",
            Surface::VehicleRoad => "vehicle road",
            Surface::SittingArea => "sitting area",
            Surface::Stairs => "stairs",
            Surface::IntersectionZone => "intersection zone",
        }
    }

    /// Nobody walks through these (an entrance is walkable: it is a door).
    pub fn is_passable(self) -> bool {
        !matches!(
            self,
            Surface::Background | Surface::Building | Surface::Obstacle | Surface::Tree
        )
    }
}

/// A rasterised synthetic map: one surface per pixel plus the shade overlay.
#[derive(Debug, Clone, PartialEq)]
pub struct CityMap {
    pub width: usize,
    pub height: usize,
    pub m_per_px: f64,
    pub surface: Vec<Surface>,
    pub shade: Vec<bool>,
}

impl CityMap {
    pub fn at(&self, x: usize, y: usize) -> Surface {
        self.surface[y * self.width + x]
    }

    /// Surface under a point in metres (clamped to the map).
    pub fn at_m(&self, x: f64, y: f64) -> Surface {
        let px = ((x / self.m_per_px).floor().max(0.0) as usize).min(self.width - 1);
        let py = ((y / self.m_per_px).floor().max(0.0) as usize).min(self.height - 1);
        self.at(px, py)
    }

    pub fn count(&self, s: Surface) -> usize {
        self.surface.iter().filter(|&&v| v == s).count()
    }
}

/// Size of a generated map.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CityLayout {
    pub width_m: f64,
    pub height_m: f64,
    pub m_per_px: f64,
}

/// A street: a centreline (vertical streets may meander) and its cross-section.
#[derive(Debug, Clone)]
struct Street {
    vertical: bool,
    base: f64,
    amp: f64,
    wavelength: f64,
    phase: f64,
    half_road: f64,
    bike: f64,
    sidewalk: f64,
}

impl Street {
    fn centre(&self, t: f64) -> f64 {
        self.base + self.amp * (std::f64::consts::TAU * t / self.wavelength + self.phase).sin()
    }

    /// Approximate distance from the centreline (exact for straight streets).
    fn distance(&self, x: f64, y: f64) -> f64 {
        let (along, across) = if self.vertical { (y, x) } else { (x, y) };
        let k = std::f64::consts::TAU / self.wavelength;
        let slope = self.amp * k * (k * along + self.phase).cos();
        (across - self.centre(along)).abs() / (1.0 + slope * slope).sqrt()
    }

    fn road_edge(&self) -> f64 {
        self.half_road + self.bike
    }

    fn outer_edge(&self) -> f64 {
        self.half_road + self.bike + self.sidewalk
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum BlockKind {
    Buildings,
    Park,
    Plaza,
    Parking,
}

struct Canvas {
    w: usize,
    h: usize,
    mpp: f64,
    surface: Vec<Option<Surface>>,
    shade: Vec<bool>,
}

impl Canvas {
    fn centre_m(&self, i: usize) -> (f64, f64) {
        (
            ((i % self.w) as f64 + 0.5) * self.mpp,
            ((i / self.w) as f64 + 0.5) * self.mpp,
        )
    }

    /// Pixel indices inside the disc, clipped to the map.
    fn disc(&self, cx: f64, cy: f64, r: f64) -> Vec<usize> {
        self.region(cx - r, cy - r, cx + r, cy + r, |x, y| {
            (x - cx).powi(2) + (y - cy).powi(2) <= r * r
        })
    }

    fn rect(&self, x0: f64, y0: f64, x1: f64, y1: f64) -> Vec<usize> {
        self.region(x0, y0, x1, y1, |_, _| true)
    }

    /// Pixels within `half_w` of the segment a-b.
    fn band(&self, a: (f64, f64), b: (f64, f64), half_w: f64) -> Vec<usize> {
        let (dx, dy) = (b.0 - a.0, b.1 - a.1);
        let len2 = (dx * dx + dy * dy).max(1e-12);
        self.region(
            a.0.min(b.0) - half_w,
            a.1.min(b.1) - half_w,
            a.0.max(b.0) + half_w,
            a.1.max(b.1) + half_w,
            |x, y| {
                let t = (((x - a.0) * dx + (y - a.1) * dy) / len2).clamp(0.0, 1.0);
                (x - a.0 - t * dx).powi(2) + (y - a.1 - t * dy).powi(2) <= half_w * half_w
            },
        )
    }

    fn region(
        &self,
        x0: f64,
        y0: f64,
        x1: f64,
        y1: f64,
        keep: impl Fn(f64, f64) -> bool,
    ) -> Vec<usize> {
        let px = |v: f64, n: usize| ((v / self.mpp).floor().max(0.0) as usize).min(n);
        let (c0, c1) = (px(x0, self.w), px(x1, self.w - 1));
        let (r0, r1) = (px(y0, self.h), px(y1, self.h - 1));
        let mut out = Vec::new();
        for r in r0..=r1.min(self.h - 1) {
            for c in c0..=c1.min(self.w - 1) {
                let (x, y) = ((c as f64 + 0.5) * self.mpp, (r as f64 + 0.5) * self.mpp);
                if keep(x, y) {
                    out.push(r * self.w + c);
                }
            }
        }
        out
    }
}

fn uniform(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.random::<f64>()
}

/// Generates one map; the same layout and generator state give the same map.
pub fn generate_city(layout: &CityLayout, rng: &mut ChaCha8Rng) -> CityMap {
    let w = ((layout.width_m / layout.m_per_px).round() as usize).max(8);
    let h = ((layout.height_m / layout.m_per_px).round() as usize).max(8);
    let mut cv = Canvas {
        w,
        h,
        mpp: layout.m_per_px,
        surface: vec![None; w * h],
        shade: vec![false; w * h],
    };
    let (wm, hm) = (w as f64 * cv.mpp, h as f64 * cv.mpp);
    let streets = place_streets(wm, hm, rng);
    paint_streets(&mut cv, &streets);
    paint_crossings(&mut cv, &streets, rng);
    fill_blocks(&mut cv, rng);
    CityMap {
        width: w,
        height: h,
        m_per_px: cv.mpp,
        surface: cv
            .surface
            .into_iter()
            .map(|s| s.unwrap_or(Surface::Grass))
            .collect(),
        shade: cv.shade,
    }
}

/// Street centrelines along one axis, at least `gap` metres apart.
fn street_positions(extent: f64, rng: &mut ChaCha8Rng) -> Vec<f64> {
    let wanted = if extent >= 70.0 {
        rng.random_range(1..=2)
    } else {
        1
    };
    let gap = 30.0;
    let mut out: Vec<f64> = Vec::new();
    for _ in 0..wanted * 8 {
        if out.len() == wanted {
            break;
        }
        let p = uniform(rng, 0.22, 0.78) * extent;
        if out.iter().all(|q| (p - q).abs() >= gap) {
            out.push(p);
        }
    }
    out.sort_by(f64::total_cmp);
    out
}

fn place_streets(wm: f64, hm: f64, rng: &mut ChaCha8Rng) -> Vec<Street> {
    let mut streets = Vec::new();
    for (vertical, extent) in [(true, wm), (false, hm)] {
        for base in street_positions(extent, rng) {
            // Only vertical streets meander: crossings stay easy to find.
            let curved = vertical && rng.random_bool(0.35);
            streets.push(Street {
                vertical,
                base,
                amp: if curved { uniform(rng, 2.5, 7.0) } else { 0.0 },
                wavelength: uniform(rng, 60.0, 140.0),
                phase: uniform(rng, 0.0, std::f64::consts::TAU),
                half_road: uniform(rng, 2.8, 4.2),
                bike: if rng.random_bool(0.4) { 1.6 } else { 0.0 },
                sidewalk: uniform(rng, 2.2, 4.0),
            });
        }
    }
    streets
}

fn paint_streets(cv: &mut Canvas, streets: &[Street]) {
    for i in 0..cv.w * cv.h {
        let (x, y) = cv.centre_m(i);
        let mut best: Option<Surface> = None;
        for s in streets {
            let d = s.distance(x, y);
            let here = if d < s.half_road {
                Some(Surface::VehicleRoad)
            } else if d < s.road_edge() {
                Some(Surface::BicycleRoad)
            } else if d < s.outer_edge() {
                Some(Surface::PedestrianRoad)
            } else {
                None
            };
            // Where streets overlap, the carriageway wins over lanes and sidewalks.
            let rank = |v: Option<Surface>| match v {
                Some(Surface::VehicleRoad) => 3,
                Some(Surface::BicycleRoad) => 2,
                Some(_) => 1,
                None => 0,
            };
            if rank(here) > rank(best) {
                best = here;
            }
        }
        cv.surface[i] = best;
    }
}

/// Zebra crossings continue each sidewalk across the other street, next to
/// every junction (most arms), plus the odd mid-block crossing.
fn paint_crossings(cv: &mut Canvas, streets: &[Street], rng: &mut ChaCha8Rng) {
    // (street index, band along y?, lo, hi)
    let mut bands: Vec<(usize, bool, f64, f64)> = Vec::new();
    let of_axis = |vertical: bool| {
        (0..streets.len())
            .filter(|&i| streets[i].vertical == vertical)
            .collect::<Vec<_>>()
    };
    for vi in of_axis(true) {
        for hi in of_axis(false) {
            let (v, hz) = (&streets[vi], &streets[hi]);
            let cx = v.centre(hz.base);
            let cy = hz.base;
            for sign in [-1.0, 1.0] {
                if rng.random_bool(0.85) {
                    // Across the vertical street, in line with the horizontal one's sidewalk.
                    let (a, b) = (
                        cy + sign * (hz.road_edge() - 0.3),
                        cy + sign * (hz.outer_edge() + 0.3),
                    );
                    bands.push((vi, true, a.min(b), a.max(b)));
                }
                if rng.random_bool(0.85) {
                    let (a, b) = (
                        cx + sign * (v.road_edge() - 0.3),
                        cx + sign * (v.outer_edge() + 0.3),
                    );
                    bands.push((hi, false, a.min(b), a.max(b)));
                }
            }
        }
    }
    for (i, s) in streets.iter().enumerate() {
        if rng.random_bool(0.3) {
            let extent = if s.vertical {
                cv.h as f64 * cv.mpp
            } else {
                cv.w as f64 * cv.mpp
            };
            let at = uniform(rng, 0.1, 0.9) * extent;
            // Keep mid-block crossings away from junctions.
            let near_junction = streets
                .iter()
                .filter(|o| o.vertical != s.vertical)
                .any(|o| (o.base - at).abs() < o.outer_edge() + 6.0);
            if !near_junction {
                bands.push((i, s.vertical, at - 1.6, at + 1.6));
            }
        }
    }
    for i in 0..cv.w * cv.h {
        let (x, y) = cv.centre_m(i);
        if !matches!(
            cv.surface[i],
            Some(Surface::VehicleRoad | Surface::BicycleRoad)
        ) {
            continue;
        }
        for &(si, along_y, lo, hi) in &bands {
            let s = &streets[si];
            let t = if along_y { y } else { x };
            if t >= lo && t <= hi && s.distance(x, y) < s.road_edge() {
                cv.surface[i] = Some(Surface::IntersectionZone);
            }
        }
    }
}

/// Chamfer (3-4) distance in metres from every unpainted pixel to the
/// nearest painted one; the map border is not a boundary.
fn distance_to_painted(cv: &Canvas, in_block: &[bool]) -> Vec<f64> {
    let (w, h) = (cv.w, cv.h);
    let big = u32::MAX / 4;
    let mut d: Vec<u32> = in_block.iter().map(|&b| if b { big } else { 0 }).collect();
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let mut v = d[i];
            if x > 0 {
                v = v.min(d[i - 1] + 3);
            }
            if y > 0 {
                v = v.min(d[i - w] + 3);
                if x > 0 {
                    v = v.min(d[i - w - 1] + 4);
                }
                if x + 1 < w {
                    v = v.min(d[i - w + 1] + 4);
                }
            }
            d[i] = v;
        }
    }
    for y in (0..h).rev() {
        for x in (0..w).rev() {
            let i = y * w + x;
            let mut v = d[i];
            if x + 1 < w {
                v = v.min(d[i + 1] + 3);
            }
            if y + 1 < h {
                v = v.min(d[i + w] + 3);
                if x + 1 < w {
                    v = v.min(d[i + w + 1] + 4);
                }
                if x > 0 {
                    v = v.min(d[i + w - 1] + 4);
                }
            }
            d[i] = v;
        }
    }
    d.into_iter()
        .map(|v| v as f64 / 3.0 * cv.mpp)
        .collect::<Vec<f64>>()
}

/// 4-connected components of the unpainted pixels.
fn blocks(cv: &Canvas) -> Vec<Vec<usize>> {
    crate::grid::connected_components(
        cv.w * cv.h,
        |i| cv.surface[i].is_none(),
        |i, push| {
            for j in neighbours4(cv, i) {
                push(j);
            }
        },
    )
}

/// A block's pixels with their distance to the block's street edge.
struct Block {
    pixels: Vec<usize>,
    edge: Vec<f64>,
    x0: f64,
    y0: f64,
    x1: f64,
    y1: f64,
}

fn fill_blocks(cv: &mut Canvas, rng: &mut ChaCha8Rng) {
    let comps = blocks(cv);
    let in_block: Vec<bool> = cv.surface.iter().map(|s| s.is_none()).collect();
    let dist = distance_to_painted(cv, &in_block);
    let mut order: Vec<usize> = (0..comps.len()).collect();
    // Big blocks first, so the guaranteed kinds land on usable space.
    order.sort_by_key(|&i| std::cmp::Reverse(comps[i].len()));
    let kinds = [BlockKind::Buildings, BlockKind::Plaza, BlockKind::Park];
    for (n, &ci) in order.iter().enumerate() {
        let pixels = &comps[ci];
        let area = pixels.len() as f64 * cv.mpp * cv.mpp;
        if area < 30.0 {
            for &i in pixels {
                cv.surface[i] = Some(Surface::Grass);
            }
            continue;
        }
        let kind = if n < kinds.len() {
            kinds[n]
        } else {
            let r: f64 = rng.random();
            match r {
                r if r < 0.4 => BlockKind::Buildings,
                r if r < 0.7 => BlockKind::Park,
                r if r < 0.88 => BlockKind::Plaza,
                _ => BlockKind::Parking,
            }
        };
        let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for &i in pixels {
            let (x, y) = cv.centre_m(i);
            x0 = x0.min(x);
            y0 = y0.min(y);
            x1 = x1.max(x);
            y1 = y1.max(y);
        }
        let block = Block {
            edge: pixels.iter().map(|&i| dist[i]).collect(),
            pixels: pixels.clone(),
            x0,
            y0,
            x1,
            y1,
        };
        match kind {
            BlockKind::Buildings => buildings(cv, &block, rng),
            BlockKind::Park => park(cv, &block, rng),
            BlockKind::Plaza => plaza(cv, &block, rng),
            BlockKind::Parking => parking(cv, &block, rng),
        }
    }
}

/// Sets `s` on those of `pixels` that are in the block mask.
fn paint(cv: &mut Canvas, mask: &[bool], pixels: &[usize], s: Surface) {
    for &i in pixels {
        if mask[i] {
            cv.surface[i] = Some(s);
        }
    }
}

fn mask_of(cv: &Canvas, b: &Block) -> Vec<bool> {
    let mut m = vec![false; cv.w * cv.h];
    for &i in &b.pixels {
        m[i] = true;
    }
    m
}

/// Building block: forecourt along the street, 1-3 buildings split by
/// alleys, entrances on the facades (some behind a few steps), planters,
/// and the buildings' cast shadows.
fn buildings(cv: &mut Canvas, b: &Block, rng: &mut ChaCha8Rng) {
    let mask = mask_of(cv, b);
    let margin = uniform(rng, 1.8, 3.5);
    let horizontal = (b.x1 - b.x0) >= (b.y1 - b.y0);
    let (lo, hi) = if horizontal {
        (b.x0, b.x1)
    } else {
        (b.y0, b.y1)
    };
    let parts = (((hi - lo) / 22.0).round() as usize).clamp(1, 3);
    let alley_w = uniform(rng, 2.5, 4.0);
    let cuts: Vec<f64> = (1..parts)
        .map(|k| lo + (hi - lo) * k as f64 / parts as f64 + uniform(rng, -2.0, 2.0))
        .collect();
    for (k, &i) in b.pixels.iter().enumerate() {
        let (x, y) = cv.centre_m(i);
        let t = if horizontal { x } else { y };
        let in_alley = cuts.iter().any(|c| (t - c).abs() < alley_w / 2.0);
        cv.surface[i] = Some(if b.edge[k] >= margin && !in_alley {
            Surface::Building
        } else {
            Surface::PedestrianRoad
        });
    }
    // Planters on the forecourt, before entrances are cut (they clear their front).
    let planters = (b.pixels.len() as f64 * cv.mpp * cv.mpp / 150.0) as usize;
    for _ in 0..planters {
        let k = rng.random_range(0..b.pixels.len());
        if b.edge[k] > 0.8 && b.edge[k] < margin - 0.9 {
            let (x, y) = cv.centre_m(b.pixels[k]);
            let d = cv.disc(x, y, uniform(rng, 0.35, 0.7));
            paint(cv, &mask, &d, Surface::Obstacle);
        }
    }
    // Facade pixels: building next to walkable forecourt or alley.
    let facade: Vec<usize> = b
        .pixels
        .iter()
        .copied()
        .filter(|&i| {
            cv.surface[i] == Some(Surface::Building)
                && neighbours4(cv, i).any(|j| cv.surface[j] == Some(Surface::PedestrianRoad))
        })
        .collect();
    if facade.is_empty() {
        return;
    }
    let doors = ((facade.len() as f64 * cv.mpp / 18.0).round() as usize).clamp(1, 6);
    let mut placed: Vec<(f64, f64)> = Vec::new();
    for _ in 0..doors * 6 {
        if placed.len() == doors {
            break;
        }
        let (x, y) = cv.centre_m(facade[rng.random_range(0..facade.len())]);
        if placed.iter().any(|p| (p.0 - x).hypot(p.1 - y) < 8.0) {
            continue;
        }
        placed.push((x, y));
        // Clear the way in front of the door first.
        let front = cv.disc(x, y, 1.8);
        for &i in &front {
            if mask[i] && cv.surface[i] == Some(Surface::Obstacle) {
                cv.surface[i] = Some(Surface::PedestrianRoad);
            }
        }
        let door: Vec<usize> = cv
            .disc(x, y, 1.0)
            .into_iter()
            .filter(|&i| cv.surface[i] == Some(Surface::Building))
            .collect();
        paint(cv, &mask, &door, Surface::Entrance);
        if rng.random_bool(0.45) {
            let steps: Vec<usize> = cv
                .disc(x, y, 2.0)
                .into_iter()
                .filter(|&i| cv.surface[i] == Some(Surface::PedestrianRoad))
                .collect();
            paint(cv, &mask, &steps, Surface::Stairs);
        }
    }
    // Shadow to the south-east of every building.
    let s = (1.5 / cv.mpp).round() as usize;
    for &i in &b.pixels {
        let (x, y) = (i % cv.w, i / cv.w);
        if x >= s && y >= s && cv.surface[i].is_some_and(|v| v != Surface::Building) {
            let j = (y - s) * cv.w + (x - s);
            if cv.surface[j] == Some(Surface::Building) {
                cv.shade[i] = true;
            }
        }
    }
}

fn neighbours4(cv: &Canvas, i: usize) -> impl Iterator<Item = usize> + '_ {
    let (x, y) = (i % cv.w, i / cv.w);
    [
        (x > 0).then(|| i - 1),
        (x + 1 < cv.w).then(|| i + 1),
        (y > 0).then(|| i - cv.w),
        (y + 1 < cv.h).then(|| i + cv.w),
    ]
    .into_iter()
    .flatten()
}

/// Points where a block meets the street, well spread, for footpaths.
fn access_points(cv: &Canvas, b: &Block, n: usize, rng: &mut ChaCha8Rng) -> Vec<(f64, f64)> {
    let rim: Vec<usize> = b
        .pixels
        .iter()
        .enumerate()
        .filter(|&(k, &i)| {
            let (x, y) = (i % cv.w, i / cv.w);
            b.edge[k] <= cv.mpp * 1.01 || x == 0 || y == 0 || x + 1 == cv.w || y + 1 == cv.h
        })
        .map(|(_, &i)| i)
        .collect();
    let mut out: Vec<(f64, f64)> = Vec::new();
    if rim.is_empty() {
        return out;
    }
    let spread = ((b.x1 - b.x0).min(b.y1 - b.y0) * 0.5).max(4.0);
    for _ in 0..n * 10 {
        if out.len() == n {
            break;
        }
        let p = cv.centre_m(rim[rng.random_range(0..rim.len())]);
        if out.iter().all(|q| (q.0 - p.0).hypot(q.1 - p.1) >= spread) {
            out.push(p);
        }
    }
    out
}

/// A bench (2 x 0.8 m, along x or y) centred at (x, y).
fn bench(cv: &mut Canvas, mask: &[bool], x: f64, y: f64, along_x: bool, only_on: Surface) {
    let (hx, hy) = if along_x { (1.0, 0.4) } else { (0.4, 1.0) };
    let px: Vec<usize> = cv
        .rect(x - hx, y - hy, x + hx, y + hy)
        .into_iter()
        .filter(|&i| cv.surface[i] == Some(only_on))
        .collect();
    paint(cv, mask, &px, Surface::SittingArea);
}

/// A tree: impassable canopy on grass (or a planter on paving), with shade.
fn tree(cv: &mut Canvas, mask: &[bool], x: f64, y: f64, r: f64, on: Surface) {
    let crown: Vec<usize> = cv
        .disc(x, y, r)
        .into_iter()
        .filter(|&i| cv.surface[i] == Some(on))
        .collect();
    paint(cv, mask, &crown, Surface::Tree);
    for i in cv.disc(x + 0.8, y + 0.8, r + 1.2) {
        if mask[i] && cv.surface[i] != Some(Surface::Tree) {
            cv.shade[i] = true;
        }
    }
}

/// A tree only where a disc `margin` wider than its crown is all `on` (and in the block).
fn tree_if_clear(cv: &mut Canvas, mask: &[bool], x: f64, y: f64, r: f64, margin: f64, on: Surface) {
    let clear = cv
        .disc(x, y, r + margin)
        .iter()
        .all(|&i| mask[i] && cv.surface[i] == Some(on));
    if clear {
        tree(cv, mask, x, y, r, on);
    }
}

/// Park: grass, footpaths from the street to a meeting point (sometimes a
/// ring around it), benches beside the paths, trees with shade.
fn park(cv: &mut Canvas, b: &Block, rng: &mut ChaCha8Rng) {
    let mask = mask_of(cv, b);
    paint(cv, &mask, &b.pixels, Surface::Grass);
    let (cx, cy) = (
        uniform(rng, 0.35, 0.65) * (b.x1 - b.x0) + b.x0,
        uniform(rng, 0.35, 0.65) * (b.y1 - b.y0) + b.y0,
    );
    let path_w = uniform(rng, 2.0, 3.0);
    let n = rng.random_range(2..=4);
    let ends = access_points(cv, b, n, rng);
    let mut segments = Vec::new();
    for &e in &ends {
        let px = cv.band(e, (cx, cy), path_w / 2.0);
        paint(cv, &mask, &px, Surface::PedestrianRoad);
        segments.push((e, (cx, cy)));
    }
    if rng.random_bool(0.5) {
        let r = uniform(rng, 3.0, 6.0);
        let ring = cv.region(
            cx - r - 2.0,
            cy - r - 2.0,
            cx + r + 2.0,
            cy + r + 2.0,
            |x, y| ((x - cx).hypot(y - cy) - r).abs() <= path_w / 2.0,
        );
        paint(cv, &mask, &ring, Surface::PedestrianRoad);
    }
    // Benches beside the paths.
    for &(a, bb) in &segments {
        let benches = rng.random_range(0..=2);
        let (dx, dy) = (bb.0 - a.0, bb.1 - a.1);
        let len = dx.hypot(dy).max(1e-9);
        for _ in 0..benches {
            let t = uniform(rng, 0.25, 0.85);
            let side = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            let off = path_w / 2.0 + 0.5;
            let (x, y) = (
                a.0 + t * dx - side * dy / len * off,
                a.1 + t * dy + side * dx / len * off,
            );
            bench(cv, &mask, x, y, dx.abs() > dy.abs(), Surface::Grass);
        }
    }
    // Trees where they leave the paths and benches clear.
    let area = b.pixels.len() as f64 * cv.mpp * cv.mpp;
    let trees = (area / 70.0) as usize;
    for _ in 0..trees * 3 {
        let k = rng.random_range(0..b.pixels.len());
        let (x, y) = cv.centre_m(b.pixels[k]);
        let r = uniform(rng, 1.2, 2.6);
        tree_if_clear(cv, &mask, x, y, r, 0.6, Surface::Grass);
    }
}

/// Plaza: paving with a fountain, benches around it, a shaded cafe
/// terrace, trees in planters, and often a flight of steps on one side.
fn plaza(cv: &mut Canvas, b: &Block, rng: &mut ChaCha8Rng) {
    let mask = mask_of(cv, b);
    paint(cv, &mask, &b.pixels, Surface::PedestrianRoad);
    let (cx, cy) = ((b.x0 + b.x1) / 2.0, (b.y0 + b.y1) / 2.0);
    let small = (b.x1 - b.x0).min(b.y1 - b.y0);
    let fountain = uniform(rng, 1.5, 3.0).min(small / 6.0);
    if rng.random_bool(0.7) {
        let px = cv.disc(cx, cy, fountain);
        paint(cv, &mask, &px, Surface::Obstacle);
    }
    let benches = rng.random_range(2..=6);
    for k in 0..benches {
        let a = std::f64::consts::TAU * (k as f64 + uniform(rng, 0.0, 0.5)) / benches as f64;
        let r = fountain + 2.2;
        bench(
            cv,
            &mask,
            cx + r * a.cos(),
            cy + r * a.sin(),
            a.sin().abs() > a.cos().abs(),
            Surface::PedestrianRoad,
        );
    }
    // Cafe terrace in one corner: a sitting area under umbrellas.
    let (tw, th) = (uniform(rng, 4.0, 8.0), uniform(rng, 3.0, 5.0));
    let corner_x = if rng.random_bool(0.5) {
        b.x0 + 2.5
    } else {
        b.x1 - 2.5 - tw
    };
    let corner_y = if rng.random_bool(0.5) {
        b.y0 + 2.5
    } else {
        b.y1 - 2.5 - th
    };
    let terrace: Vec<usize> = cv
        .rect(corner_x, corner_y, corner_x + tw, corner_y + th)
        .into_iter()
        .filter(|&i| cv.surface[i] == Some(Surface::PedestrianRoad))
        .collect();
    paint(cv, &mask, &terrace, Surface::SittingArea);
    for &i in &terrace {
        if mask[i] {
            cv.shade[i] = true;
        }
    }
    let planters = rng.random_range(2..=6);
    for _ in 0..planters {
        let k = rng.random_range(0..b.pixels.len());
        if b.edge[k] > 2.5 {
            let (x, y) = cv.centre_m(b.pixels[k]);
            let r = uniform(rng, 0.8, 1.4);
            tree_if_clear(cv, &mask, x, y, r, 0.8, Surface::PedestrianRoad);
        }
    }
    if rng.random_bool(0.65) {
        // Steps along the middle of one side: the plaza is raised.
        let side = rng.random_range(0..4);
        let depth = uniform(rng, 1.5, 2.5);
        let (mx, my) = ((b.x1 - b.x0) * 0.25, (b.y1 - b.y0) * 0.25);
        let steps: Vec<usize> = b
            .pixels
            .iter()
            .enumerate()
            .filter(|&(k, &i)| {
                let (x, y) = cv.centre_m(i);
                let on_side = match side {
                    0 => y < b.y0 + depth + 0.5 && x > b.x0 + mx && x < b.x1 - mx,
                    1 => y > b.y1 - depth - 0.5 && x > b.x0 + mx && x < b.x1 - mx,
                    2 => x < b.x0 + depth + 0.5 && y > b.y0 + my && y < b.y1 - my,
                    _ => x > b.x1 - depth - 0.5 && y > b.y0 + my && y < b.y1 - my,
                };
                on_side && b.edge[k] < depth
            })
            .map(|(_, &i)| i)
            .filter(|&i| cv.surface[i] == Some(Surface::PedestrianRoad))
            .collect();
        paint(cv, &mask, &steps, Surface::Stairs);
    }
}

/// Parking lot with a footway through it, a kerb strip and a pay machine.
fn parking(cv: &mut Canvas, b: &Block, rng: &mut ChaCha8Rng) {
    let mask = mask_of(cv, b);
    let kerb = uniform(rng, 1.2, 2.0);
    for (k, &i) in b.pixels.iter().enumerate() {
        cv.surface[i] = Some(if b.edge[k] < kerb {
            Surface::PedestrianRoad
        } else {
            Surface::Parking
        });
    }
    let horizontal = (b.x1 - b.x0) >= (b.y1 - b.y0);
    let (cx, cy) = ((b.x0 + b.x1) / 2.0, (b.y0 + b.y1) / 2.0);
    let (a, e) = if horizontal {
        ((b.x0, cy), (b.x1, cy))
    } else {
        ((cx, b.y0), (cx, b.y1))
    };
    let walk = cv.band(a, e, 1.0);
    paint(cv, &mask, &walk, Surface::PedestrianRoad);
    let machine = cv.disc(cx + 1.6, cy + 1.6, 0.4);
    paint(cv, &mask, &machine, Surface::Obstacle);
    // A grass island with a tree at one end.
    let (gx, gy) = if horizontal {
        (b.x0 + (b.x1 - b.x0) * 0.2, cy + 4.0)
    } else {
        (cx + 4.0, b.y0 + (b.y1 - b.y0) * 0.2)
    };
    let island: Vec<usize> = cv
        .disc(gx, gy, 2.0)
        .into_iter()
        .filter(|&i| cv.surface[i] == Some(Surface::Parking))
        .collect();
    paint(cv, &mask, &island, Surface::Grass);
    tree(cv, &mask, gx, gy, 1.0, Surface::Grass);
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn city(seed: u64, size: f64) -> CityMap {
        let layout = CityLayout {
            width_m: size,
            height_m: size,
            m_per_px: 0.1,
        };
        generate_city(&layout, &mut ChaCha8Rng::seed_from_u64(seed))
    }

    #[test]
    fn every_scene_has_the_main_classes() {
        for seed in 0..4 {
            let m = city(seed, 80.0);
            for s in [
                Surface::VehicleRoad,
                Surface::PedestrianRoad,
                Surface::Building,
                Surface::Entrance,
                Surface::SittingArea,
            ] {
                assert!(m.count(s) > 0, "seed {seed}: no {s:?}");
            }
            assert!(m.shade.iter().any(|&v| v));
        }
    }

    #[test]
    fn same_seed_same_map_and_seeds_differ() {
        assert_eq!(city(7, 40.0), city(7, 40.0));
        assert_ne!(city(7, 40.0).surface, city(8, 40.0).surface);
    }

    #[test]
    fn crossings_lie_on_the_carriageway() {
        let m = city(3, 80.0);
        assert!(m.count(Surface::IntersectionZone) > 0);
        // Every crossing pixel touches road, lane, sidewalk or another crossing pixel.
        for y in 1..m.height - 1 {
            for x in 1..m.width - 1 {
                if m.at(x, y) == Surface::IntersectionZone {
                    let ok =
                        [(x - 1, y), (x + 1, y), (x, y - 1), (x, y + 1)]
                            .iter()
                            .all(|&(a, b)| {
                                matches!(
                                    m.at(a, b),
                                    Surface::IntersectionZone
                                        | Surface::VehicleRoad
                                        | Surface::BicycleRoad
                                        | Surface::PedestrianRoad
                                )
                            });
                    assert!(ok, "crossing pixel ({x},{y}) beside a block");
                }
            }
        }
    }
}
