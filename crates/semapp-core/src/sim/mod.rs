//! Synthetic scenes: procedural 13-class city maps ([`city`]) and simulated
//! pedestrians on them ([`walk`]), written in the formats the importers read
//! (colour PNG + `labelmap.txt` + `*_shades.png`, SDD `annotations.txt` with
//! an `estimated_scales.yaml`), so synthetic data takes the same code path as
//! real data. Everything is determined by the seed: the same seed gives
//! byte-identical files.

pub mod city;
pub mod walk;

use std::io::Write;
use std::path::{Path, PathBuf};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

pub use city::{generate_city, CityLayout, CityMap, Surface};
pub use walk::{simulate_pedestrians, Behaviour, PlaceWeights, WalkStats};

use crate::dataset::{DatasetWriter, Scene, SceneMeta};
use crate::import::{
    import_map, import_map_streamed, ImportError, ImportOptions, MapSource, TrackSource,
};
use crate::io::at as io;
use crate::semantics::{ClassSet, SHADED_AREA};
use crate::tracks::TrackSet;

#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error(transparent)]
    Io(#[from] crate::io::IoError),
    #[error("{path}: cannot write image: {source}")]
    Image {
        path: PathBuf,
        source: image::ImageError,
    },
    #[error("{path}: {message}")]
    Manifest { path: PathBuf, message: String },
    #[error("invalid simulation setting: {0}")]
    Config(String),
    #[error(transparent)]
    Import(#[from] Box<ImportError>),
}

type Result<T> = std::result::Result<T, SimError>;

/// Everything that defines a synthetic dataset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimConfig {
    pub scenes: usize,
    pub seed: u64,
    pub width_m: f64,
    pub height_m: f64,
    /// Metres per pixel of the map image.
    pub map_m_per_px: f64,
    /// Metres per pixel of the annotation "video" (finer than the map, as in SDD).
    pub video_m_per_px: f64,
    pub behaviour: Behaviour,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            scenes: 8,
            seed: 0,
            width_m: 80.0,
            height_m: 80.0,
            map_m_per_px: 0.1,
            video_m_per_px: 0.025,
            behaviour: Behaviour::default(),
        }
    }
}

impl SimConfig {
    pub fn validate(&self) -> Result<()> {
        let b = &self.behaviour;
        let bad = |m: String| Err(SimError::Config(m));
        if self.scenes == 0 {
            return bad("at least one scene".into());
        }
        if !(self.width_m >= 20.0 && self.height_m >= 20.0) || self.width_m * self.height_m > 2.5e7
        {
            return bad(format!(
                "scene size {}x{} m: each side at least 20 m, at most 25 km² in all",
                self.width_m, self.height_m
            ));
        }
        if !(self.map_m_per_px > 0.0 && self.map_m_per_px <= 0.4) {
            return bad(format!(
                "map resolution {} m/px: use (0, 0.4] (cells are 0.4 m)",
                self.map_m_per_px
            ));
        }
        // Pixels are held several times over while a map is drawn and walked.
        let pixels = (self.width_m / self.map_m_per_px) * (self.height_m / self.map_m_per_px);
        if pixels > 1e8 {
            return bad(format!(
                "{:.0} million map pixels at {} m/px: at most 100 million (raise the \
                 map resolution, e.g. 0.4 m/px for a city-sized map)",
                pixels / 1e6,
                self.map_m_per_px
            ));
        }
        if !(self.video_m_per_px > 0.0 && self.video_m_per_px <= 0.2) {
            return bad(format!(
                "annotation resolution {} m/px: use (0, 0.2]",
                self.video_m_per_px
            ));
        }
        if !(b.arrival_rate >= 0.0 && b.arrival_rate <= 20.0) {
            return bad(format!(
                "arrival rate {}/s: use [0, 20] (0: the map alone)",
                b.arrival_rate
            ));
        }
        // Routing keeps fields over the map for its places, whose number
        // grows with the area: pedestrians are walked on town-sized maps only.
        if b.arrival_rate > 0.0 && self.width_m * self.height_m > 1e6 {
            return bad(format!(
                "scene size {}x{} m: pedestrians are simulated on at most 1 km²; \
                 for a larger city give --rate 0 (the map alone, to predict on)",
                self.width_m, self.height_m
            ));
        }
        if !(b.duration_s > 0.0 && b.duration_s <= 7200.0 && b.warmup_s >= 0.0) {
            return bad(format!(
                "duration {} s: use (0, 7200], warm-up >= 0",
                b.duration_s
            ));
        }
        if !(b.dt_s > 0.0 && b.dt_s <= 0.5) {
            return bad(format!("time step {} s: use (0, 0.5]", b.dt_s));
        }
        for (what, w) in [("origin", &b.origins), ("destination", &b.destinations)] {
            let all = [w.border, w.entrance, w.sitting];
            if all.iter().any(|v| !(*v >= 0.0 && v.is_finite())) || all.iter().sum::<f64>() <= 0.0 {
                return bad(format!(
                    "{what} weights {all:?}: non-negative, not all zero"
                ));
            }
        }
        if b.origins.border + b.origins.entrance <= 0.0 {
            return bad("origins need border or entrance weight (sitting areas are stops)".into());
        }
        Ok(())
    }

    /// Name of scene `i`.
    pub fn scene_name(&self, i: usize) -> String {
        format!("city-{i:03}")
    }
}

/// One simulated scene in memory.
#[derive(Debug, Clone, PartialEq)]
pub struct SimScene {
    pub name: String,
    pub map: CityMap,
    pub tracks: TrackSet,
    pub stats: WalkStats,
}

/// Generates scene `index` of a configuration (independent of the others,
/// so scenes can be made in parallel and still be reproducible).
pub fn simulate_scene(cfg: &SimConfig, index: usize) -> SimScene {
    let name = cfg.scene_name(index);
    let mut rng = ChaCha8Rng::seed_from_u64(crate::crops::scene_seed(cfg.seed, &name));
    let layout = CityLayout {
        width_m: cfg.width_m,
        height_m: cfg.height_m,
        m_per_px: cfg.map_m_per_px,
    };
    let map = generate_city(&layout, &mut rng);
    let (tracks, stats) = if cfg.behaviour.arrival_rate > 0.0 {
        simulate_pedestrians(&map, &cfg.behaviour, &mut rng)
    } else {
        let none = WalkStats {
            pedestrians: 0,
            places: 0,
            unroutable: 0,
        };
        (TrackSet::default(), none)
    };
    SimScene {
        name,
        map,
        tracks,
        stats,
    }
}

/// The 14-entry legend of the 13-class maps, as CVAT writes it.
pub fn sdd13_labelmap_text() -> String {
    let set = ClassSet::sdd13();
    let mut s = String::from("# label:color_rgb:parts:actions\n");
    for c in &set.channels {
        for name in c.name.split('/') {
            s.push_str(&format!(
                "{name}:{},{},{}::\n",
                c.color[0], c.color[1], c.color[2]
            ));
        }
    }
    s
}

/// File names inside one scene folder.
pub const MAP_FILE: &str = "map.png";
pub const SHADES_FILE: &str = "map_shades.png";
pub const LABELMAP_FILE: &str = "labelmap.txt";
pub const ANNOTATIONS_FILE: &str = "annotations.txt";
pub const MANIFEST_FILE: &str = "sim.json";
pub const SCALES_FILE: &str = "estimated_scales.yaml";

/// `sim.json`: how the folder was made and what is in it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimManifest {
    pub generator: String,
    pub config: SimConfig,
    pub scenes: Vec<SceneEntry>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneEntry {
    pub name: String,
    pub width_px: usize,
    pub height_px: usize,
    pub tracks: usize,
    pub samples: usize,
    pub stats: WalkStats,
}

/// Writes one scene folder: map, shades, labelmap, SDD annotations.
pub fn write_scene_files(dir: &Path, scene: &SimScene, video_m_per_px: f64) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let m = &scene.map;
    let set = ClassSet::sdd13();
    let colour = |s: Surface| {
        let name = s.legend_name();
        set.channels
            .iter()
            .find(|c| c.name.split('/').any(|n| n == name))
            .map(|c| c.color)
            .unwrap_or([0, 0, 0])
    };
    let palette: Vec<[u8; 3]> = Surface::ALL.iter().map(|&s| colour(s)).collect();
    let mut rgb = image::RgbImage::new(m.width as u32, m.height as u32);
    for (i, px) in rgb.pixels_mut().enumerate() {
        px.0 = palette[m.surface[i] as usize];
    }
    let map_path = dir.join(MAP_FILE);
    rgb.save(&map_path).map_err(|source| SimError::Image {
        path: map_path.clone(),
        source,
    })?;
    let shade_colour = set
        .channels
        .iter()
        .find(|c| c.name == SHADED_AREA)
        .map(|c| c.color)
        .unwrap_or([86, 50, 0]);
    let mut rgba = image::RgbaImage::new(m.width as u32, m.height as u32);
    for (i, px) in rgba.pixels_mut().enumerate() {
        let a = if m.shade[i] { 255 } else { 0 };
        px.0 = [shade_colour[0], shade_colour[1], shade_colour[2], a];
    }
    let shades_path = dir.join(SHADES_FILE);
    rgba.save(&shades_path).map_err(|source| SimError::Image {
        path: shades_path.clone(),
        source,
    })?;
    let lm = dir.join(LABELMAP_FILE);
    std::fs::write(&lm, sdd13_labelmap_text()).map_err(io(&lm))?;
    let ann = dir.join(ANNOTATIONS_FILE);
    let file = std::fs::File::create(&ann).map_err(io(&ann))?;
    let mut w = std::io::BufWriter::new(file);
    write_sdd_annotations(&scene.tracks, video_m_per_px, &mut w).map_err(io(&ann))?;
    w.flush().map_err(io(&ann))?;
    Ok(())
}

/// SDD rows `track xmin ymin xmax ymax frame lost occluded generated "label"`
/// at 30 fps: a 0.5 m box around each position, rounded to whole pixels.
pub fn write_sdd_annotations(
    tracks: &TrackSet,
    m_per_px: f64,
    out: &mut impl Write,
) -> std::io::Result<()> {
    let half = (0.25 / m_per_px).round().max(1.0) as i64;
    for t in &tracks.tracks {
        for s in &t.samples {
            let cx = (s.x / m_per_px).round() as i64;
            let cy = (s.y / m_per_px).round() as i64;
            let frame = (s.t * 30.0).round() as i64;
            writeln!(
                out,
                "{} {} {} {} {} {} 0 0 0 \"{}\"",
                t.id,
                cx - half,
                cy - half,
                cx + half,
                cy + half,
                frame,
                t.label
            )?;
        }
    }
    Ok(())
}

/// Simulates every scene of `cfg` into `out` (created; an earlier
/// simulation there is replaced, anything else is refused). Files are
/// written to a staging folder first, so a failure leaves nothing behind.
/// `progress` is called once per finished scene.
pub fn write_simulation(
    cfg: &SimConfig,
    out: &Path,
    progress: &(dyn Fn(&SimScene) + Sync),
) -> Result<SimManifest> {
    cfg.validate()?;
    if out.exists() {
        let empty = std::fs::read_dir(out).map_err(io(out))?.next().is_none();
        if !empty && !out.join(MANIFEST_FILE).exists() {
            return Err(SimError::Manifest {
                path: out.to_owned(),
                message: format!(
                    "exists and is not a simulation folder (no {MANIFEST_FILE}); pick another output"
                ),
            });
        }
    }
    let parent = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_owned(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&parent).map_err(io(&parent))?;
    let staging = tempfile::Builder::new()
        .prefix(".sim-staging-")
        .tempdir_in(&parent)
        .map_err(io(&parent))?;
    use rayon::prelude::*;
    let entries: Vec<Result<SceneEntry>> = (0..cfg.scenes)
        .into_par_iter()
        .map(|i| {
            let scene = simulate_scene(cfg, i);
            write_scene_files(
                &staging.path().join(&scene.name),
                &scene,
                cfg.video_m_per_px,
            )?;
            progress(&scene);
            Ok(SceneEntry {
                name: scene.name.clone(),
                width_px: scene.map.width,
                height_px: scene.map.height,
                tracks: scene.tracks.len(),
                samples: scene.tracks.sample_count(),
                stats: scene.stats,
            })
        })
        .collect();
    let scenes = entries.into_iter().collect::<Result<Vec<_>>>()?;
    let mut scales = String::from("# metres per pixel of each scene's annotations (SDD layout)\n");
    for s in &scenes {
        scales.push_str(&format!(
            "{}:\n  video0:\n    certainty: 1.0\n    scale: {}\n",
            s.name, cfg.video_m_per_px
        ));
    }
    let sp = staging.path().join(SCALES_FILE);
    std::fs::write(&sp, scales).map_err(io(&sp))?;
    let manifest = SimManifest {
        generator: format!("semapp {}", env!("CARGO_PKG_VERSION")),
        config: cfg.clone(),
        scenes,
    };
    let mp = staging.path().join(MANIFEST_FILE);
    let json = serde_json::to_string_pretty(&manifest).map_err(|e| SimError::Manifest {
        path: mp.clone(),
        message: e.to_string(),
    })?;
    std::fs::write(&mp, json + "\n").map_err(io(&mp))?;
    if out.exists() {
        std::fs::remove_dir_all(out).map_err(io(out))?;
    }
    let kept = staging.keep();
    std::fs::rename(&kept, out).map_err(io(out))?;
    Ok(manifest)
}

/// Reads `sim.json` of a simulation folder.
pub fn read_manifest(dir: &Path) -> Result<SimManifest> {
    let p = dir.join(MANIFEST_FILE);
    let text = crate::io::read_to_string(&p)?;
    serde_json::from_str(&text).map_err(|e| SimError::Manifest {
        path: p.clone(),
        message: e.to_string(),
    })
}

/// Imports every scene of a simulation folder through the ordinary map
/// importer (colour PNG, shades overlay, SDD annotations), in memory.
pub fn import_simulation(dir: &Path, opts: &ImportOptions) -> Result<Vec<Scene>> {
    let manifest = read_manifest(dir)?;
    use rayon::prelude::*;
    manifest
        .scenes
        .par_iter()
        .map(|s| {
            let mut scene = import_map(&scene_source(dir, &manifest, s), opts).map_err(Box::new)?;
            mark_simulated(&mut scene.meta, &manifest, s);
            Ok(scene)
        })
        .collect()
}

/// [`import_simulation`] straight into a dataset's staging, one scene at a
/// time, each scene's semantics written as they are rasterised (a city-sized
/// map never holds its class fractions in memory). Returns the scenes'
/// metadata; the caller commits the writer.
pub fn import_simulation_into(
    dir: &Path,
    opts: &ImportOptions,
    writer: &mut DatasetWriter,
) -> Result<Vec<SceneMeta>> {
    let manifest = read_manifest(dir)?;
    let mut metas = Vec::with_capacity(manifest.scenes.len());
    for s in &manifest.scenes {
        let src = scene_source(dir, &manifest, s);
        let parts = writer
            .add_streamed(&s.name, |sink| {
                let mut parts = import_map_streamed(&src, opts, sink)?;
                mark_simulated(&mut parts.meta, &manifest, s);
                Ok::<_, ImportError>(parts)
            })
            .map_err(Box::new)?;
        metas.push(parts.meta);
    }
    Ok(metas)
}

fn scene_source(dir: &Path, manifest: &SimManifest, s: &SceneEntry) -> MapSource {
    let d = dir.join(&s.name);
    MapSource {
        name: s.name.clone(),
        map: d.join(MAP_FILE),
        class_set: ClassSet::sdd13(),
        metres_per_pixel: manifest.config.map_m_per_px,
        shades: Some(d.join(SHADES_FILE)),
        // A map simulated without pedestrians has no ground truth.
        tracks: (manifest.config.behaviour.arrival_rate > 0.0).then(|| TrackSource::Sdd {
            path: d.join(ANNOTATIONS_FILE),
            metres_per_pixel: manifest.config.video_m_per_px,
            labels: vec!["Pedestrian".into()],
        }),
        reference: Some(d.join(MAP_FILE)),
    }
}

fn mark_simulated(meta: &mut SceneMeta, manifest: &SimManifest, s: &SceneEntry) {
    meta.provenance.source = "sim".into();
    meta.provenance.notes = format!(
        "semapp sim, seed {}, {} pedestrians",
        manifest.config.seed, s.stats.pedestrians
    );
}

#[cfg(test)]
mod tests;
