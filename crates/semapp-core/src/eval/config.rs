//! What a cross-validation is configured with (saved as `crossval.json`
//! and embedded in its report): the methods, the folds' grouping and the
//! recipes.

use serde::{Deserialize, Serialize};

use crate::baselines::{LogLinearConfig, PriorKind};
use crate::crops::{CropSampler, Symmetry};
use crate::dataset::Target;
pub use crate::dataset::{scene_of, GroupBy};
use crate::metrics::GroundDistance;
use crate::models::ModelKind;
use crate::objective::{Objective, TargetScale};
use crate::predict::Stitching;
use crate::train::{Recipe, Selection};

/// A method name that does not parse.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct ParseMethodError(pub String);

/// A method under evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "type")]
pub enum Method {
    Network {
        kind: ModelKind,
        preset: String,
        mask_ratio: f64,
        /// What it is trained against (the paper's loss by default).
        #[serde(default)]
        objective: Objective,
        /// How its windows are combined into the test map.
        #[serde(default)]
        stitching: Stitching,
        /// Networks trained with seeds `seed`, `seed + 1`, ... whose
        /// predicted distributions are averaged (1: a single network).
        #[serde(default = "one")]
        members: usize,
        /// Added to the seed of every member (`@seedK`: another draw of
        /// the same network, to measure the spread between seeds).
        #[serde(default)]
        seed_offset: usize,
        /// Weights every fold's training starts from (`@init=RUN`: a run
        /// directory or `.bpk`, e.g. pretrained on simulated cities).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        init: Option<String>,
        /// Scale each member's correction to its prior by the weight with
        /// the lowest KL on the fold's validation maps (`@shrink`, see
        /// [`crate::predict::CORRECTION_WEIGHTS`]); the training is shared
        /// with the network without it.
        #[serde(default, skip_serializing_if = "std::ops::Not::not")]
        shrink: bool,
        /// Mix each member's distribution with its prior's, the prior's
        /// share the one with the lowest KL on the fold's validation maps
        /// (`@mix`, see [`crate::predict::PRIOR_MIXES`]); after `@shrink`'s
        /// weight when both are given; the training is shared.
        #[serde(default, skip_serializing_if = "std::ops::Not::not")]
        prior_mix: bool,
        /// Train each map against its prior refitted without it, grouped as
        /// the folds are (`@xfit`, see [`crate::train::TrainConfig::cross_fit_prior`]):
        /// its own training runs.
        #[serde(default, skip_serializing_if = "std::ops::Not::not")]
        cross_fit: bool,
        /// Further targets the network learns beside the one scored
        /// (`@also=stops`, several joined by `+`): one network with a head
        /// per target, trained on their losses together, its best epoch
        /// chosen on all of them (on the scored one alone under
        /// [`crate::train::Selection::ValKlFirst`]); only the scored
        /// target's head is reported. Its own training runs.
        #[serde(default, skip_serializing_if = "Vec::is_empty")]
        also: Vec<Target>,
        /// After choosing its best epoch on the fold's validation maps,
        /// train again on the training and validation maps together for
        /// that many epochs (same seed, same learning-rate schedule, its
        /// prior refitted on them too) and predict with that (`@refit`):
        /// the validation maps spent on choosing become training maps.
        /// The first training is shared with the network without it.
        #[serde(default, skip_serializing_if = "std::ops::Not::not")]
        refit: bool,
    },
    /// Uniform prior over walkable cells.
    Uniform,
    /// Per-class mean density from the training maps.
    ClassPrior,
    /// The log-linear model of multi-scale class context (least-absolute-deviations regression for speed).
    LogLinear,
    /// The equal-weight mixture of other methods of the same
    /// cross-validation (`blend(A,B,...)`): their predicted distributions
    /// (or speeds) averaged cell by cell, read from their predictions on
    /// the same test map, so it trains nothing. Across families (semapp2
    /// with CNN-31) it is the ensemble that `@ensN` is across seeds; its KL
    /// is at most the mean of its parts' KLs.
    Blend { parts: Vec<Method> },
}

fn one() -> usize {
    1
}

impl Method {
    /// `semapp2[:preset][/objective][@option...]`, the same for
    /// `mae-semapp2` and `semapp`; `uniform`, `class-prior`, `log-linear`.
    /// Objectives: `paper` (the default), `poisson`, `poisson+class-prior`,
    /// `poisson+log-linear` (see [`Objective`]). Options: `@tta` (predict
    /// every window under the 8 symmetries of the square and average),
    /// `@taper` (weight overlapping windows towards their centres), `@ensN`
    /// (N networks from consecutive seeds, their distributions averaged),
    /// `@seedK` (seeds start at `seed + K`), `@init=RUN` (every training
    /// starts from that run's `best.bpk` or that `.bpk` file), `@shrink`
    /// (the correction to the prior scaled by a weight chosen on the
    /// validation maps; objectives with a prior only), `@mix` (the
    /// predicted distribution mixed with the prior's, its share chosen on
    /// the validation maps; objectives with a prior only), `@xfit` (each
    /// training map against its prior refitted without it, or without its
    /// place under `--group-by scene`; objectives with a prior only),
    /// `@also=T[+T...]` (the network also learns targets T beside the one
    /// scored, e.g. `@also=stops`), `@refit` (retrained on the training and
    /// validation maps for the epochs chosen on the validation maps).
    /// `blend(A,B,...)` is the equal-weight mixture of the methods A, B,
    /// ... (at least two, no blend among them).
    pub fn parse(spec: &str, mask_ratio: f64) -> Result<Self, ParseMethodError> {
        if let Some(inner) = spec.strip_prefix("blend(") {
            return Self::parse_blend(spec, inner, mask_ratio);
        }
        let mut parts = spec.split('@');
        let spec = parts.next().unwrap_or_default();
        let mut stitching = Stitching::default();
        let mut members = 1;
        let mut seed_offset = 0;
        let mut init = None;
        let mut shrink = false;
        let mut prior_mix = false;
        let mut cross_fit = false;
        let mut refit = false;
        let mut also: Vec<Target> = Vec::new();
        for option in parts {
            match option {
                "tta" => stitching.symmetries = Symmetry::ALL.to_vec(),
                "shrink" => shrink = true,
                "mix" => prior_mix = true,
                "xfit" => cross_fit = true,
                "refit" => refit = true,
                "taper" => stitching.taper = true,
                o if o.starts_with("init=") && o.len() > 5 => init = Some(o[5..].to_string()),
                o if o.starts_with("also=") => {
                    for t in o[5..].split('+') {
                        let t: Target = t.parse().map_err(|e| {
                            ParseMethodError(format!("in \"@{o}\" of \"{spec}\": {e}"))
                        })?;
                        if also.contains(&t) {
                            return Err(ParseMethodError(format!(
                                "\"@{o}\" in \"{spec}\" names {t} twice"
                            )));
                        }
                        also.push(t);
                    }
                }
                o => match (
                    o.strip_prefix("ens").map(str::parse::<usize>),
                    o.strip_prefix("seed").map(str::parse::<usize>),
                ) {
                    (Some(Ok(n)), _) if n >= 2 => members = n,
                    (_, Some(Ok(k))) => seed_offset = k,
                    _ => {
                        return Err(ParseMethodError(format!(
                            "unknown option \"@{o}\" in \"{spec}\": use @tta, @taper, @ensN \
                             (N >= 2 networks), @seedK, @init=RUN, @shrink, @mix, @xfit, \
                             @also=TARGET or @refit"
                        )))
                    }
                },
            }
        }
        let (spec, objective) = match spec.split_once('/') {
            Some((s, o)) => (s, o.parse().map_err(ParseMethodError)?),
            None => (spec, Objective::Paper),
        };
        let (name, preset) = spec.split_once(':').unwrap_or((spec, ""));
        match name {
            "uniform" | "class-prior" | "log-linear"
                if stitching != Stitching::default()
                    || members > 1
                    || seed_offset > 0
                    || init.is_some()
                    || shrink
                    || prior_mix
                    || cross_fit
                    || refit
                    || !also.is_empty() =>
            {
                Err(ParseMethodError(format!(
                    "{name} is not a network: @tta, @taper, @ensN, @seedK, @init, @shrink, @mix, @xfit, @also and @refit apply to networks only"
                )))
            }
            "uniform" => Ok(Method::Uniform),
            "class-prior" => Ok(Method::ClassPrior),
            "log-linear" => Ok(Method::LogLinear),
            other => {
                let kind = ModelKind::parse(other).map_err(|e| ParseMethodError(e.to_string()))?;
                if refit && (shrink || prior_mix) {
                    return Err(ParseMethodError(format!(
                        "@refit in \"{spec}\" trains on the validation maps that @shrink and @mix \
                         choose on: use one or the other"
                    )));
                }
                if (shrink || prior_mix || cross_fit) && objective.prior().is_none() {
                    return Err(ParseMethodError(format!(
                        "@shrink, @mix and @xfit in \"{spec}\" concern a correction to a prior: use the \
                         objective poisson+class-prior or poisson+log-linear (mae+... for speed)"
                    )));
                }
                let preset = if preset.is_empty() {
                    kind.default_preset().to_string()
                } else {
                    preset.to_string()
                };
                Ok(Method::Network {
                    kind,
                    preset,
                    mask_ratio: if kind == ModelKind::MaeSemapp2 {
                        mask_ratio
                    } else {
                        0.0
                    },
                    objective,
                    stitching,
                    members,
                    seed_offset,
                    init,
                    shrink,
                    prior_mix,
                    cross_fit,
                    also,
                    refit,
                })
            }
        }
    }

    fn parse_blend(spec: &str, inner: &str, mask_ratio: f64) -> Result<Self, ParseMethodError> {
        let Some(inner) = inner.strip_suffix(')') else {
            return Err(ParseMethodError(format!(
                "\"{spec}\": a blend is blend(A,B,...), its methods inside one pair of parentheses"
            )));
        };
        let mut parts: Vec<Method> = Vec::new();
        for part in inner.split(',').map(str::trim) {
            if part.contains(['(', ')']) {
                return Err(ParseMethodError(format!(
                    "\"{spec}\": a blend's parts are methods, not blends: list every method in one blend"
                )));
            }
            let method = Self::parse(part, mask_ratio)
                .map_err(|e| ParseMethodError(format!("in \"{spec}\": {e}")))?;
            if parts.contains(&method) {
                return Err(ParseMethodError(format!(
                    "\"{spec}\": {part} is listed twice (the blend's weights are equal)"
                )));
            }
            parts.push(method);
        }
        if parts.len() < 2 {
            return Err(ParseMethodError(format!(
                "\"{spec}\": a blend mixes at least two methods, e.g. \
                 blend(semapp2/poisson+log-linear,semapp/poisson+log-linear)"
            )));
        }
        Ok(Method::Blend { parts })
    }

    /// The name of the training run behind member `k` of this method: the
    /// single network's run for seed offset 0, `...-seedN` for offset N, so
    /// every stitching, ensemble and seed variant reuses the finished runs
    /// of the others instead of training again.
    pub fn run_label(&self, k: usize) -> String {
        let (base, offset) = match self {
            Method::Network {
                kind,
                preset,
                mask_ratio,
                objective,
                seed_offset,
                init,
                cross_fit,
                also,
                ..
            } => (
                network_label(*kind, preset, *mask_ratio, *objective)
                    + &init_label(init)
                    + (if *cross_fit { "-xfit" } else { "" })
                    + &also_label(also),
                *seed_offset,
            ),
            other => (other.label(), 0),
        };
        match offset + k {
            0 => base,
            n => format!("{base}-seed{n}"),
        }
    }

    /// Name used in file names and tables.
    pub fn label(&self) -> String {
        match self {
            Method::Uniform => "uniform".into(),
            Method::ClassPrior => "class-prior".into(),
            Method::LogLinear => "log-linear".into(),
            Method::Blend { parts } => format!(
                "blend-{}",
                parts
                    .iter()
                    .map(Method::label)
                    .collect::<Vec<_>>()
                    .join("-and-")
            ),
            Method::Network {
                kind,
                preset,
                mask_ratio,
                objective,
                stitching,
                members,
                seed_offset,
                init,
                shrink,
                prior_mix,
                cross_fit,
                also,
                refit,
            } => {
                let mut label = network_label(*kind, preset, *mask_ratio, *objective);
                label.push_str(&init_label(init));
                if *cross_fit {
                    label.push_str("-xfit");
                }
                label.push_str(&also_label(also));
                if !stitching.symmetries.is_empty() {
                    label.push_str("-tta");
                }
                if stitching.taper {
                    label.push_str("-taper");
                }
                if *members > 1 {
                    label.push_str(&format!("-ens{members}"));
                }
                if *seed_offset > 0 {
                    label.push_str(&format!("-seed{seed_offset}"));
                }
                if *shrink {
                    label.push_str("-shrink");
                }
                if *prior_mix {
                    label.push_str("-mix");
                }
                if *refit {
                    label.push_str("-refit");
                }
                label
            }
        }
    }
}

/// A comma-separated list of methods split into their names, the commas
/// inside a `blend(...)` kept (`"a,blend(b,c)"` -> `["a", "blend(b,c)"]`).
pub fn split_methods(list: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut depth = 0usize;
    let mut current = String::new();
    for c in list.chars() {
        match c {
            '(' => depth += 1,
            ')' => depth = depth.saturating_sub(1),
            ',' if depth == 0 => {
                out.push(std::mem::take(&mut current));
                continue;
            }
            _ => {}
        }
        current.push(c);
    }
    out.push(current);
    out.into_iter()
        .map(|s| s.trim().to_owned())
        .filter(|s| !s.is_empty())
        .collect()
}

/// `-init-<run>` for a network started from a run's weights (the run
/// directory's name, or the `.bpk` file's stem), else nothing.
fn init_label(init: &Option<String>) -> String {
    let Some(init) = init else {
        return String::new();
    };
    let p = std::path::Path::new(init);
    let name = if p.extension().is_some_and(|e| e == "bpk") {
        match (p.file_stem(), p.parent().and_then(|d| d.file_name())) {
            (Some(stem), Some(dir)) if stem == "best" => dir.to_string_lossy(),
            (Some(stem), _) => stem.to_string_lossy(),
            _ => p.to_string_lossy(),
        }
    } else {
        p.file_name()
            .map_or_else(|| p.to_string_lossy(), |n| n.to_string_lossy())
    };
    let name: String = name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect();
    format!("-init-{name}")
}

/// `-also-<target>...` for a network that learns further targets, else nothing.
fn also_label(also: &[Target]) -> String {
    also.iter().map(|t| format!("-also-{t}")).collect()
}

/// A network's name from what it is trained as (kind, preset, masking,
/// objective), without how it predicts or how many seeds are averaged.
fn network_label(kind: ModelKind, preset: &str, mask_ratio: f64, objective: Objective) -> String {
    let base = match kind {
        ModelKind::MaeSemapp2 => {
            format!(
                "{kind}-{preset}-m{:02}",
                (mask_ratio * 100.0).round() as u32
            )
        }
        _ => format!("{kind}-{preset}"),
    };
    match objective {
        Objective::Paper => base,
        Objective::Poisson { prior: None } => format!("{base}-poisson"),
        Objective::Poisson {
            prior: Some(PriorKind::ClassPrior),
        } => format!("{base}-poisson-cp"),
        Objective::Poisson {
            prior: Some(PriorKind::LogLinear),
        } => format!("{base}-poisson-ll"),
        Objective::Mae { prior: None } => format!("{base}-mae"),
        Objective::Mae {
            prior: Some(PriorKind::ClassPrior),
        } => format!("{base}-mae-cp"),
        Objective::Mae {
            prior: Some(PriorKind::LogLinear),
        } => format!("{base}-mae-ll"),
    }
}

/// Everything a cross-validation depends on (saved as `crossval.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CrossvalConfig {
    pub methods: Vec<Method>,
    pub target: Target,
    /// Test maps, one fold each.
    pub folds: Vec<String>,
    /// Validation maps per fold, drawn by seed from the non-test maps.
    pub val_count: usize,
    pub seed: u64,
    pub crop_size: usize,
    pub patch: usize,
    pub vit_recipe: Recipe,
    pub cnn_recipe: Recipe,
    pub crops: CropSampler,
    pub symmetries: Vec<Symmetry>,
    pub val_crops_per_scene: usize,
    pub target_scale: TargetScale,
    /// Sliding-window stride for whole-map prediction.
    pub stride: usize,
    pub ground: GroundDistanceName,
    pub dataset: String,
    /// Which maps a fold keeps out of training besides its test map.
    #[serde(default)]
    pub group_by: GroupBy,
    /// What the validation maps are drawn as: single maps, or whole places
    /// (`Scene`: no validation map shares its place with a training map, so
    /// choices made on them are made for places the network has not seen).
    #[serde(default)]
    pub val_group_by: GroupBy,
    /// The log-linear baseline's features and penalty (also the networks'
    /// prior when they use it).
    #[serde(default)]
    pub loglinear: LogLinearConfig,
    /// How networks trained with the Poisson objective pick their best
    /// epoch (networks with the paper's objective follow the paper: by
    /// validation loss).
    #[serde(default)]
    pub selection: Selection,
    /// The CNN's dropout probability instead of its preset's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cnn_dropout: Option<f64>,
    /// The ViTs' dropout probability instead of their presets' (none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vit_dropout: Option<f64>,
}

/// Serializable ground distance.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GroundDistanceName {
    Manhattan,
    Euclidean,
}

impl From<GroundDistanceName> for GroundDistance {
    fn from(g: GroundDistanceName) -> Self {
        match g {
            GroundDistanceName::Manhattan => GroundDistance::Manhattan,
            GroundDistanceName::Euclidean => GroundDistance::Euclidean,
        }
    }
}
