//! Pedestrians: trips between entrances, the map border and sitting areas,
//! stochastic routes over class-dependent costs, walking with a social
//! force, and dwelling.
//!
//! Routes follow a Boltzmann policy on the exact cost-to-go of each
//! destination (Dijkstra on a 0.4 m grid, 8-connected, no corner cutting):
//! at every cell a move is chosen with probability proportional to
//! `exp(-excess / T)`, where `excess` is how much the move adds to the
//! optimal remaining cost. This is the soft-min path choice of MaxEnt
//! planners with the hard value standing in for the soft one; each person
//! draws their own temperature, so some take the optimal route, some wander.

use std::cmp::Ordering;
use std::collections::BinaryHeap;

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::city::{CityMap, Surface};
use crate::priors::traverse_segment;
use crate::tracks::{Sample, Track, TrackSet};

/// Relative weights of the kinds of places where trips start or end.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PlaceWeights {
    pub border: f64,
    pub entrance: f64,
    pub sitting: f64,
}

/// How the simulated people choose, route, walk and stop.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Behaviour {
    /// Pedestrians arriving per second (Poisson).
    pub arrival_rate: f64,
    /// Recorded seconds (after a warm-up that fills the scene).
    pub duration_s: f64,
    pub warmup_s: f64,
    /// Simulation and recording step.
    pub dt_s: f64,
    /// Where trips start (sitting areas are never an origin).
    pub origins: PlaceWeights,
    /// Where trips go; a sitting area is a stop on the way to a second destination.
    pub destinations: PlaceWeights,
    /// Cost per metre by surface (legend order), relative to a pedestrian
    /// road; `None` is impassable.
    pub cost_per_m: [Option<f64>; 13],
    /// Walking speed by surface, as a factor of the person's preferred speed.
    pub speed_factor: [f64; 13],
    /// Multiplier of the cost in the shade (people like it).
    pub shade_cost: f64,
    /// Preferred speed: mean and standard deviation, m/s.
    pub speed_mps: (f64, f64),
    /// Route temperature (cost units): median of a log-normal per person.
    pub temperature: f64,
    /// Dwell at a sitting area, seconds (uniform range).
    pub sitting_dwell_s: (f64, f64),
    /// Probability of stopping at a destination entrance, and the dwell range.
    pub entrance_stop: f64,
    pub entrance_dwell_s: (f64, f64),
    /// Social force: strength (m/s²) and range (m) of the repulsion.
    pub social_strength: f64,
    pub social_range_m: f64,
}

impl Default for Behaviour {
    fn default() -> Self {
        use Surface::*;
        let mut cost = [None; 13];
        let mut speed = [1.0; 13];
        for (s, c, v) in [
            (PedestrianRoad, 1.0, 1.0),
            (Entrance, 1.0, 0.8),
            (SittingArea, 1.3, 0.7),
            (Stairs, 1.6, 0.55),
            (IntersectionZone, 1.1, 1.1),
            (Grass, 2.4, 0.9),
            (Parking, 2.0, 0.95),
            (BicycleRoad, 3.0, 1.05),
            (VehicleRoad, 14.0, 1.15),
        ] {
            cost[s as usize] = Some(c);
            speed[s as usize] = v;
        }
        Self {
            arrival_rate: 0.5,
            duration_s: 600.0,
            warmup_s: 90.0,
            dt_s: 0.2,
            origins: PlaceWeights {
                border: 0.55,
                entrance: 0.45,
                sitting: 0.0,
            },
            destinations: PlaceWeights {
                border: 0.45,
                entrance: 0.35,
                sitting: 0.2,
            },
            cost_per_m: cost,
            speed_factor: speed,
            shade_cost: 0.95,
            speed_mps: (1.3, 0.18),
            temperature: 0.35,
            sitting_dwell_s: (20.0, 120.0),
            entrance_stop: 0.6,
            entrance_dwell_s: (2.5, 10.0),
            social_strength: 1.2,
            social_range_m: 0.35,
        }
    }
}

/// The planning grid: one cell per `cell_m`, passable only if every pixel is.
pub(crate) struct PlanGrid {
    pub w: usize,
    pub h: usize,
    pub cell_m: f64,
    pub passable: Vec<bool>,
    pub surface: Vec<Surface>,
    cost: Vec<f64>,
    speed: Vec<f64>,
}

impl PlanGrid {
    pub fn new(map: &CityMap, cell_m: f64, b: &Behaviour) -> Self {
        let k = cell_m / map.m_per_px;
        let w = (map.width as f64 / k).floor() as usize;
        let h = (map.height as f64 / k).floor() as usize;
        let n = w * h;
        let mut grid = PlanGrid {
            w,
            h,
            cell_m,
            passable: vec![false; n],
            surface: vec![Surface::Background; n],
            cost: vec![f64::INFINITY; n],
            speed: vec![1.0; n],
        };
        for cy in 0..h {
            for cx in 0..w {
                let (x0, x1) = ((cx as f64 * k) as usize, ((cx + 1) as f64 * k) as usize);
                let (y0, y1) = ((cy as f64 * k) as usize, ((cy + 1) as f64 * k) as usize);
                let mut counts = [0usize; 13];
                let mut shade = 0usize;
                let mut cost = 0.0;
                let mut ok = true;
                for y in y0..y1.min(map.height) {
                    for x in x0..x1.min(map.width) {
                        let s = map.at(x, y);
                        counts[s as usize] += 1;
                        shade += map.shade[y * map.width + x] as usize;
                        match b.cost_per_m[s as usize] {
                            Some(c) if s.is_passable() => cost += c,
                            _ => ok = false,
                        }
                    }
                }
                let total: usize = counts.iter().sum();
                let i = cy * w + cx;
                let major = (0..13).max_by_key(|&c| (counts[c], 13 - c)).unwrap_or(0);
                grid.surface[i] = Surface::ALL[major];
                grid.speed[i] = b.speed_factor[major];
                if ok && total > 0 {
                    grid.passable[i] = true;
                    let shaded = shade as f64 / total as f64;
                    grid.cost[i] = cost / total as f64 * (1.0 + shaded * (b.shade_cost - 1.0));
                }
            }
        }
        grid
    }

    pub fn cell_of(&self, x: f64, y: f64) -> Option<usize> {
        let (cx, cy) = ((x / self.cell_m).floor(), (y / self.cell_m).floor());
        (cx >= 0.0 && cy >= 0.0 && (cx as usize) < self.w && (cy as usize) < self.h)
            .then(|| cy as usize * self.w + cx as usize)
    }

    pub fn centre(&self, i: usize) -> (f64, f64) {
        (
            ((i % self.w) as f64 + 0.5) * self.cell_m,
            ((i / self.w) as f64 + 0.5) * self.cell_m,
        )
    }

    /// Passable 8-neighbours with the cost of the step; no diagonal past a blocked corner.
    fn moves(&self, i: usize) -> impl Iterator<Item = (usize, f64)> + '_ {
        let (x, y) = ((i % self.w) as i64, (i / self.w) as i64);
        const DIRS: [(i64, i64); 8] = [
            (1, 0),
            (-1, 0),
            (0, 1),
            (0, -1),
            (1, 1),
            (1, -1),
            (-1, 1),
            (-1, -1),
        ];
        DIRS.iter().filter_map(move |&(dx, dy)| {
            let free = |a: i64, b: i64| {
                a >= 0
                    && b >= 0
                    && (a as usize) < self.w
                    && (b as usize) < self.h
                    && self.passable[b as usize * self.w + a as usize]
            };
            if !free(x + dx, y + dy)
                || (dx != 0 && dy != 0 && !(free(x + dx, y) && free(x, y + dy)))
            {
                return None;
            }
            let j = (y + dy) as usize * self.w + (x + dx) as usize;
            let len = if dx != 0 && dy != 0 {
                std::f64::consts::SQRT_2
            } else {
                1.0
            } * self.cell_m;
            Some((j, len * 0.5 * (self.cost[i] + self.cost[j])))
        })
    }

    /// Whether the straight segment between two points stays on passable cells.
    pub fn segment_clear(&self, a: (f64, f64), b: (f64, f64)) -> bool {
        let s = 1.0 / self.cell_m;
        let mut clear = true;
        let (w, h) = (self.w, self.h);
        let inside = |p: (f64, f64)| p.0 >= 0.0 && p.1 >= 0.0 && p.0 < w as f64 && p.1 < h as f64;
        let (pa, pb) = ((a.0 * s, a.1 * s), (b.0 * s, b.1 * s));
        if !inside(pa) || !inside(pb) {
            return false;
        }
        traverse_segment(pa, pb, w, h, |cx, cy, _| {
            clear &= self.passable[cy * w + cx];
        });
        clear
    }

    /// Cost to reach any of `goal` from every cell (infinite where unreachable).
    pub fn cost_to_go(&self, goal: &[usize]) -> Vec<f64> {
        let mut d = vec![f64::INFINITY; self.w * self.h];
        let mut heap = BinaryHeap::new();
        for &g in goal {
            d[g] = 0.0;
            heap.push(Entry(0.0, g));
        }
        while let Some(Entry(dist, i)) = heap.pop() {
            if dist > d[i] {
                continue;
            }
            // Moves are symmetric, so costs from the goal equal costs to it.
            for (j, c) in self.moves(i) {
                let nd = dist + c;
                if nd < d[j] {
                    d[j] = nd;
                    heap.push(Entry(nd, j));
                }
            }
        }
        d
    }

    /// One route from `start` down the cost-to-go field, by the Boltzmann policy.
    pub fn sample_route(
        &self,
        field: &[f64],
        start: usize,
        temperature: f64,
        rng: &mut ChaCha8Rng,
    ) -> Vec<usize> {
        let mut route = vec![start];
        let mut cur = start;
        let mut prev = usize::MAX;
        let budget = 4 * (field[start] / (self.cell_m * 0.9)) as usize + 60;
        let mut cand: Vec<(usize, f64)> = Vec::with_capacity(8);
        while field[cur] > 0.0 {
            cand.clear();
            for (j, c) in self.moves(cur) {
                if j != prev && field[j].is_finite() {
                    cand.push((j, (c + field[j] - field[cur]).max(0.0)));
                }
            }
            if cand.is_empty() {
                break;
            }
            let greedy = route.len() > budget;
            let next = if greedy || temperature <= 0.0 {
                cand.iter()
                    .min_by(|a, b| a.1.total_cmp(&b.1))
                    .map(|c| c.0)
                    .unwrap_or(cur)
            } else {
                let total: f64 = cand.iter().map(|c| (-c.1 / temperature).exp()).sum();
                let mut u = rng.random::<f64>() * total;
                let mut pick = cand[cand.len() - 1].0;
                for &(j, q) in &cand {
                    u -= (-q / temperature).exp();
                    if u <= 0.0 {
                        pick = j;
                        break;
                    }
                }
                pick
            };
            prev = cur;
            cur = next;
            route.push(cur);
            if route.len() > budget * 2 {
                break;
            }
        }
        route
    }
}

#[derive(PartialEq)]
struct Entry(f64, usize);

impl Eq for Entry {}

impl Ord for Entry {
    fn cmp(&self, other: &Self) -> Ordering {
        // Min-heap on distance; ties by cell for a deterministic order.
        other.0.total_cmp(&self.0).then(other.1.cmp(&self.1))
    }
}

impl PartialOrd for Entry {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum PlaceKind {
    Border,
    Entrance,
    Sitting,
}

/// A place where trips start or end: a stretch of walkable map border, a
/// door, or a sitting area.
pub(crate) struct Place {
    pub kind: PlaceKind,
    pub cells: Vec<usize>,
}

/// Border stretches (split every 10 m), doors and sitting areas.
pub(crate) fn find_places(g: &PlanGrid) -> Vec<Place> {
    let mut places = Vec::new();
    let enterable = |i: usize| {
        g.passable[i]
            && matches!(
                g.surface[i],
                Surface::PedestrianRoad
                    | Surface::Grass
                    | Surface::Parking
                    | Surface::Stairs
                    | Surface::IntersectionZone
            )
    };
    let max_run = (10.0 / g.cell_m).round() as usize;
    let edges: [Vec<usize>; 4] = [
        (0..g.w).collect(),
        (0..g.w).map(|x| (g.h - 1) * g.w + x).collect(),
        (1..g.h - 1).map(|y| y * g.w).collect(),
        (1..g.h - 1).map(|y| y * g.w + g.w - 1).collect(),
    ];
    for edge in &edges {
        let mut run: Vec<usize> = Vec::new();
        for &i in edge.iter().chain(std::iter::once(&usize::MAX)) {
            if i != usize::MAX && enterable(i) && run.len() < max_run {
                run.push(i);
            } else {
                if run.len() >= 3 {
                    places.push(Place {
                        kind: PlaceKind::Border,
                        cells: std::mem::take(&mut run),
                    });
                }
                run.clear();
                if i != usize::MAX && enterable(i) {
                    run.push(i);
                }
            }
        }
    }
    for (surface, kind) in [
        (Surface::Entrance, PlaceKind::Entrance),
        (Surface::SittingArea, PlaceKind::Sitting),
    ] {
        let comps = crate::grid::connected_components(
            g.w * g.h,
            |i| g.passable[i] && g.surface[i] == surface,
            |i, push| {
                for (j, _) in g.moves(i) {
                    push(j);
                }
            },
        );
        for cells in comps.into_iter().filter(|c| c.len() >= 2) {
            places.push(Place { kind, cells });
        }
    }
    places
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Walking,
    Dwelling { until: f64 },
    Done,
}

struct Leg {
    place: usize,
    dwell_s: f64,
}

struct Person {
    v0: f64,
    temperature: f64,
    pos: (f64, f64),
    vel: (f64, f64),
    legs: Vec<Leg>,
    leg: usize,
    route: Vec<usize>,
    next: usize,
    phase: Phase,
    anchor: (f64, f64),
    /// Where and when the person last made headway.
    last_headway: ((f64, f64), f64),
    samples: Vec<Sample>,
}

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    // Box-Muller: one standard normal draw.
    let u1: f64 = rng.random::<f64>().max(1e-12);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

fn pick_weighted(rng: &mut ChaCha8Rng, weights: &[f64]) -> Option<usize> {
    let total: f64 = weights.iter().sum();
    if total <= 0.0 {
        return None;
    }
    let mut u = rng.random::<f64>() * total;
    for (i, &w) in weights.iter().enumerate() {
        u -= w;
        if u <= 0.0 && w > 0.0 {
            return Some(i);
        }
    }
    weights.iter().rposition(|&w| w > 0.0)
}

/// What the simulation produced besides the tracks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct WalkStats {
    pub pedestrians: usize,
    pub places: usize,
    /// Trips dropped because no destination was reachable from their start.
    pub unroutable: usize,
}

/// Simulates pedestrians on a map; the same map, behaviour and generator
/// state give the same tracks.
pub fn simulate_pedestrians(
    map: &CityMap,
    b: &Behaviour,
    rng: &mut ChaCha8Rng,
) -> (TrackSet, WalkStats) {
    let grid = PlanGrid::new(map, 0.4, b);
    let places = find_places(&grid);
    let fields: Vec<Vec<f64>> = places.iter().map(|p| grid.cost_to_go(&p.cells)).collect();
    let by_kind = |k: PlaceKind| -> Vec<usize> {
        (0..places.len()).filter(|&i| places[i].kind == k).collect()
    };
    let kinds = [PlaceKind::Border, PlaceKind::Entrance, PlaceKind::Sitting];
    let lists: Vec<Vec<usize>> = kinds.iter().map(|&k| by_kind(k)).collect();
    let weights = |w: &PlaceWeights| [w.border, w.entrance, w.sitting];
    let mut stats = WalkStats {
        pedestrians: 0,
        places: places.len(),
        unroutable: 0,
    };

    // Picks a destination reachable from `from` (and at least 8 m away).
    let choose = |rng: &mut ChaCha8Rng, from: usize, exclude: usize, w: [f64; 3]| {
        let avail: Vec<f64> = (0..3)
            .map(|k| if lists[k].is_empty() { 0.0 } else { w[k] })
            .collect();
        for _ in 0..40 {
            let k = pick_weighted(rng, &avail)?;
            let p = lists[k][rng.random_range(0..lists[k].len())];
            if p != exclude && fields[p][from].is_finite() && fields[p][from] > 8.0 {
                return Some(p);
            }
        }
        None
    };

    let mut people: Vec<Person> = Vec::new();
    let total_s = b.warmup_s + b.duration_s;
    let mut next_arrival = -(rng.random::<f64>().max(1e-12)).ln() / b.arrival_rate;
    let steps = (total_s / b.dt_s).round() as usize;
    for step in 0..=steps {
        let t = step as f64 * b.dt_s;
        while next_arrival <= t {
            next_arrival += -(rng.random::<f64>().max(1e-12)).ln() / b.arrival_rate;
            let origin_w = weights(&b.origins);
            let avail: Vec<f64> = (0..2)
                .map(|k| {
                    if lists[k].is_empty() {
                        0.0
                    } else {
                        origin_w[k]
                    }
                })
                .collect();
            let Some(k) = pick_weighted(rng, &avail) else {
                continue;
            };
            let origin = lists[k][rng.random_range(0..lists[k].len())];
            let cells = &places[origin].cells;
            let start = cells[rng.random_range(0..cells.len())];
            let Some(dest) = choose(rng, start, origin, weights(&b.destinations)) else {
                stats.unroutable += 1;
                continue;
            };
            let mut legs = Vec::new();
            let dwell = |rng: &mut ChaCha8Rng, kind: PlaceKind| match kind {
                PlaceKind::Sitting => uniform(rng, b.sitting_dwell_s),
                PlaceKind::Entrance if rng.random_bool(b.entrance_stop.clamp(0.0, 1.0)) => {
                    uniform(rng, b.entrance_dwell_s)
                }
                _ => 0.0,
            };
            legs.push(Leg {
                place: dest,
                dwell_s: dwell(rng, places[dest].kind),
            });
            if places[dest].kind == PlaceKind::Sitting {
                let mut w = weights(&b.destinations);
                w[2] = 0.0;
                let from = places[dest].cells[0];
                match choose(rng, from, dest, w) {
                    Some(d2) => legs.push(Leg {
                        place: d2,
                        dwell_s: dwell(rng, places[d2].kind),
                    }),
                    None => legs[0].dwell_s = 0.0,
                }
            }
            let temperature = b.temperature * (0.5 * normal(rng)).exp();
            let route = grid.sample_route(&fields[legs[0].place], start, temperature, rng);
            let (cx, cy) = grid.centre(start);
            let j = grid.cell_m * 0.3;
            let pos = (cx + uniform(rng, (-j, j)), cy + uniform(rng, (-j, j)));
            people.push(Person {
                v0: (b.speed_mps.0 + b.speed_mps.1 * normal(rng)).clamp(0.6, 2.0),
                temperature,
                pos,
                vel: (0.0, 0.0),
                legs,
                leg: 0,
                route,
                next: 0,
                phase: Phase::Walking,
                anchor: pos,
                last_headway: (pos, t),
                samples: Vec::new(),
            });
            stats.pedestrians += 1;
        }
        advance(&mut people, &grid, &fields, b, t, rng);
        if t >= b.warmup_s {
            let tr = t - b.warmup_s;
            for p in people.iter_mut().filter(|p| p.phase != Phase::Done) {
                p.samples.push(Sample {
                    t: tr,
                    x: p.pos.0,
                    y: p.pos.1,
                });
            }
        }
    }
    let tracks = people
        .into_iter()
        .filter(|p| p.samples.len() >= 2)
        .enumerate()
        .map(|(i, p)| Track {
            id: i as u64,
            label: "Pedestrian".into(),
            samples: p.samples,
        })
        .collect();
    (TrackSet { tracks }, stats)
}

fn uniform(rng: &mut ChaCha8Rng, (lo, hi): (f64, f64)) -> f64 {
    lo + (hi - lo) * rng.random::<f64>()
}

/// One step of every person: steering to the route, social repulsion,
/// moves that never leave passable cells, arrivals and dwelling.
fn advance(
    people: &mut [Person],
    grid: &PlanGrid,
    fields: &[Vec<f64>],
    b: &Behaviour,
    t: f64,
    rng: &mut ChaCha8Rng,
) {
    let dt = b.dt_s;
    // Only walkers push: people sitting on a bench or standing in a
    // doorway are out of the flow.
    let positions: Vec<Option<(f64, f64)>> = people
        .iter()
        .map(|p| (p.phase == Phase::Walking).then_some(p.pos))
        .collect();
    for (pi, p) in people.iter_mut().enumerate() {
        match p.phase {
            Phase::Done => continue,
            Phase::Dwelling { until } => {
                if t >= until {
                    p.leg += 1;
                    if p.leg >= p.legs.len() {
                        p.phase = Phase::Done;
                        continue;
                    }
                    let start = grid.cell_of(p.pos.0, p.pos.1).unwrap_or(0);
                    p.route =
                        grid.sample_route(&fields[p.legs[p.leg].place], start, p.temperature, rng);
                    p.next = 0;
                    p.last_headway = (p.pos, t);
                    p.phase = Phase::Walking;
                } else {
                    // Standing people shift their weight a little.
                    let j = 0.02;
                    let cand = (
                        p.anchor.0 + uniform(rng, (-j, j)),
                        p.anchor.1 + uniform(rng, (-j, j)),
                    );
                    if grid.segment_clear(p.pos, cand) {
                        p.pos = cand;
                    }
                    continue;
                }
            }
            Phase::Walking => {}
        }
        let last = p.route.len() - 1;
        while p.next <= last && dist(p.pos, grid.centre(p.route[p.next])) < 0.45 {
            p.next += 1;
        }
        // A wandering route may double back: skip to a later waypoint already reached.
        for k in (p.next + 1..=(p.next + 4).min(last)).rev() {
            if dist(p.pos, grid.centre(p.route[k])) < 0.45 {
                p.next = k + 1;
                break;
            }
        }
        if p.next > last {
            let leg = &p.legs[p.leg];
            p.vel = (0.0, 0.0);
            p.anchor = p.pos;
            // A zero dwell still ends the leg on the next step.
            p.phase = Phase::Dwelling {
                until: t + leg.dwell_s,
            };
            continue;
        }
        let aim = grid.centre(p.route[(p.next + 1).min(last)]);
        let here = grid.cell_of(p.pos.0, p.pos.1).unwrap_or(p.route[p.next]);
        let speed = p.v0 * grid.speed[here];
        let dir = unit((aim.0 - p.pos.0, aim.1 - p.pos.1));
        let desired = (dir.0 * speed, dir.1 * speed);
        let mut force = (0.0, 0.0);
        for (qi, q) in positions.iter().enumerate() {
            let Some(q) = q else { continue };
            if qi == pi {
                continue;
            }
            let d = dist(p.pos, *q);
            if !(1e-6..=2.0).contains(&d) {
                continue;
            }
            let n = ((p.pos.0 - q.0) / d, (p.pos.1 - q.1) / d);
            // People mostly react to those ahead of them.
            let ahead = -(n.0 * dir.0 + n.1 * dir.1);
            let weight = 0.35 + 0.65 * (1.0 + ahead) / 2.0;
            let f = b.social_strength * ((0.6 - d) / b.social_range_m).exp() * weight;
            force.0 += f * n.0;
            force.1 += f * n.1;
        }
        // People step aside rather than brake: keep most of the sideways
        // part of the push and little of the part along the walking direction.
        let along = force.0 * dir.0 + force.1 * dir.1;
        let side = (force.0 - along * dir.0, force.1 - along * dir.1);
        let force = (side.0 + 0.3 * along * dir.0, side.1 + 0.3 * along * dir.1);
        let tau = 0.5;
        let mut vel = (
            p.vel.0 + ((desired.0 - p.vel.0) / tau + force.0) * dt,
            p.vel.1 + ((desired.1 - p.vel.1) / tau + force.1) * dt,
        );
        let vmax = 1.4 * speed;
        let vn = (vel.0 * vel.0 + vel.1 * vel.1).sqrt();
        if vn > vmax {
            vel = (vel.0 * vmax / vn, vel.1 * vmax / vn);
        }
        let toward = |target: (f64, f64), pos: (f64, f64)| {
            let d = (target.0 - pos.0, target.1 - pos.1);
            let len = (d.0 * d.0 + d.1 * d.1).sqrt();
            let s = (speed * dt).min(len);
            let u = unit(d);
            (u.0 * s / dt, u.1 * s / dt)
        };
        let candidates = [
            vel,
            desired,
            toward(grid.centre(p.route[p.next]), p.pos),
            toward(grid.centre(here), p.pos),
        ];
        let mut moved = false;
        for (k, v) in candidates.iter().enumerate() {
            let to = (p.pos.0 + v.0 * dt, p.pos.1 + v.1 * dt);
            if grid.segment_clear(p.pos, to) {
                p.pos = to;
                p.vel = *v;
                moved = true;
                if k == 3 {
                    // Pushed off the route: plan again from here.
                    p.route =
                        grid.sample_route(&fields[p.legs[p.leg].place], here, p.temperature, rng);
                    p.next = 0;
                }
                break;
            }
        }
        if !moved {
            p.vel = (0.0, 0.0);
        }
        // Someone who makes no headway for 3 s (a jam, a dead end of a
        // wandering route) plans again from where they stand.
        if dist(p.pos, p.last_headway.0) > 0.6 {
            p.last_headway = (p.pos, t);
        } else if t - p.last_headway.1 > 3.0 {
            let here = grid.cell_of(p.pos.0, p.pos.1).unwrap_or(here);
            p.route = grid.sample_route(&fields[p.legs[p.leg].place], here, p.temperature, rng);
            p.next = 0;
            p.last_headway = (p.pos, t);
        }
    }
}

fn dist(a: (f64, f64), b: (f64, f64)) -> f64 {
    (a.0 - b.0).hypot(a.1 - b.1)
}

fn unit(v: (f64, f64)) -> (f64, f64) {
    let n = (v.0 * v.0 + v.1 * v.1).sqrt();
    if n < 1e-12 {
        (0.0, 0.0)
    } else {
        (v.0 / n, v.1 / n)
    }
}
