//! Cross-validation reports: `report.json` and `report.md`.
//!
//! The metrics depend on the target. Distributions (occupancy, dwell,
//! stops): `kl` = KL(P‖Q), `reverse_kl`, `paper_emd`, `spatial_emd_m`
//! (lower is better). Speed, on the cells where the ground truth saw
//! someone pass: `speed_mae_mps`, `speed_rmse_mps` (lower is better) and
//! `speed_bias_mps` (mean signed error; 0 is best).
//!
//! `report.json` schema:
//! ```text
//! {
//!   "config":   the CrossvalConfig (crossval.json),
//!   "per_map":  [{ "test", "method", "train": [..], "val": [..],
//!                  "metrics": { <metric>: value, .., "spatial_emd_method" (distributions) },
//!                  "seconds" }],
//!   "summary":  [{ "method", "maps", <metric>: { "n", "mean", "std_population", "std_sample" } }],
//!   "pairwise": [{ "a", "b", "maps", "metric", "a_wins", "b_wins", "ties", "wilcoxon_p",
//!                  "second_metric", "wilcoxon_p_second" }]
//! }
//! ```
//! Pairwise rows compare two methods on the maps both finished; a "win" is
//! a strictly lower value of the target's first metric (KL(P‖Q), or the
//! speed MAE) on a map; the second metric is the spatial EMD or the speed
//! RMSE.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::config::CrossvalConfig;
use super::stats::{summarize, wilcoxon_signed_rank, Summary};
use crate::dataset::Target;
use crate::metrics::{Scores, SpeedErrors};
use crate::train::EpochRecord;

/// KL(class prior) − KL(method) on the same test map, in nats: what a
/// method knows beyond the semantic classes (higher is better; the class
/// prior's own is 0). Filled in by [`CrossvalReport::build`] on the maps
/// where the class prior ran.
pub const INFO_GAIN: &str = "info_gain";

/// The metrics reported for a target: (key in JSON, column title).
pub fn metric_columns(target: Target) -> &'static [(&'static str, &'static str)] {
    if target.is_distribution() {
        &[
            ("kl", "KL(P‖Q)"),
            ("reverse_kl", "KL(Q‖P)"),
            ("paper_emd", "paper EMD"),
            ("spatial_emd_m", "spatial EMD (m)"),
            (INFO_GAIN, "info gain (nats)"),
        ]
    } else {
        &[
            ("speed_mae_mps", "speed MAE (m/s)"),
            ("speed_rmse_mps", "speed RMSE (m/s)"),
            ("speed_bias_mps", "speed bias (m/s)"),
        ]
    }
}

/// The metric that decides pairwise wins, and the second one tested.
pub fn paired_metrics(target: Target) -> (&'static str, &'static str) {
    if target.is_distribution() {
        ("kl", "spatial_emd_m")
    } else {
        ("speed_mae_mps", "speed_rmse_mps")
    }
}

/// The metrics of one prediction, by key (see [`metric_columns`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetricRow {
    /// How the spatial EMD was computed (distributions only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub spatial_emd_method: Option<String>,
    #[serde(flatten)]
    pub values: BTreeMap<String, f64>,
}

impl MetricRow {
    fn new(spatial_emd_method: Option<String>, values: &[(&str, f64)]) -> Self {
        Self {
            spatial_emd_method,
            values: values.iter().map(|(k, v)| (k.to_string(), *v)).collect(),
        }
    }

    pub fn get(&self, key: &str) -> Option<f64> {
        self.values.get(key).copied()
    }

    /// `title value` pairs in column order, for progress lines.
    pub fn describe(&self) -> String {
        metric_columns(Target::Occupancy)
            .iter()
            .chain(metric_columns(Target::Speed))
            .filter_map(|(k, title)| self.get(k).map(|v| format!("{title} {v:.4}")))
            .collect::<Vec<_>>()
            .join("  ")
    }
}

impl From<&Scores> for MetricRow {
    fn from(s: &Scores) -> Self {
        let values = [
            ("kl", s.kl),
            ("reverse_kl", s.reverse_kl),
            ("paper_emd", s.paper_emd),
            ("spatial_emd_m", s.spatial_emd.metres),
        ];
        Self::new(Some(s.spatial_emd.method.to_string()), &values)
    }
}

impl From<&SpeedErrors> for MetricRow {
    fn from(s: &SpeedErrors) -> Self {
        let values = [
            ("speed_mae_mps", s.mae),
            ("speed_rmse_mps", s.rmse),
            ("speed_bias_mps", s.bias),
        ];
        Self::new(None, &values)
    }
}

/// One method on one test map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapResult {
    pub test: String,
    pub method: String,
    /// The maps it was fitted on (under `@refit`, the validation maps too).
    pub train: Vec<String>,
    pub val: Vec<String>,
    pub metrics: MetricRow,
    pub seconds: f64,
    /// A network's training history, epoch by epoch (its learning curve).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub curve: Vec<EpochRecord>,
    /// The epoch whose weights predicted (of the first member): 0 when no
    /// epoch beat the untrained network, i.e. the prior it corrects.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub best_epoch: Option<usize>,
    /// The correction weight each member of a `@shrink` network predicted
    /// with, as chosen on the fold's validation maps.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub correction_weights: Vec<f64>,
    /// The prior's share each member of a `@mix` network predicted with,
    /// as chosen on the fold's validation maps.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub prior_mixes: Vec<f64>,
}

/// Two scores of one map that differ by no more than the rounding of the
/// f32 predictions they come from (relative 1e-6): a tie, not a win, and
/// left out of the signed-rank test as a zero difference is. A network
/// that kept its prior scores the prior's value up to such rounding.
pub fn same_score(x: f64, y: f64) -> bool {
    (x - y).abs() <= 1e-6 * x.abs().max(y.abs())
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MethodSummary {
    pub method: String,
    pub maps: usize,
    /// Summary per metric key.
    #[serde(flatten)]
    pub metrics: BTreeMap<String, Summary>,
}

impl MethodSummary {
    pub fn get(&self, key: &str) -> Option<&Summary> {
        self.metrics.get(key)
    }

    /// `method | maps | <metric> | ..` as markdown cells (mean ± population
    /// std) in the target's column order, for every table that lists methods.
    pub fn table_cells(&self, target: Target) -> String {
        let mut cells = format!("{} | {}", self.method, self.maps);
        for (k, _) in metric_columns(target) {
            match self.get(k) {
                Some(s) if s.n > 0 => {
                    cells.push_str(&format!(" | {:.4} ± {:.4}", s.mean, s.std_population))
                }
                _ => cells.push_str(" | -"),
            }
        }
        cells
    }
}

/// The header of a table of [`MethodSummary::table_cells`] rows, after
/// the `leading` column titles (e.g. `&["data"]`).
pub fn summary_table_header(target: Target, leading: &[&str]) -> String {
    let titles: Vec<&str> = leading
        .iter()
        .copied()
        .chain(["method", "maps"])
        .chain(metric_columns(target).iter().map(|(_, t)| *t))
        .collect();
    format!(
        "| {} |\n|{}\n",
        titles.join(" | "),
        " --- |".repeat(titles.len())
    )
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Pairwise {
    pub a: String,
    pub b: String,
    pub maps: usize,
    /// The metric that decides wins (the target's first).
    pub metric: String,
    pub a_wins: usize,
    pub b_wins: usize,
    pub ties: usize,
    pub wilcoxon_p: Option<f64>,
    pub second_metric: String,
    pub wilcoxon_p_second: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CrossvalReport {
    pub config: CrossvalConfig,
    pub per_map: Vec<MapResult>,
    pub summary: Vec<MethodSummary>,
    pub pairwise: Vec<Pairwise>,
}

impl CrossvalReport {
    pub fn build(config: &CrossvalConfig, mut per_map: Vec<MapResult>) -> Self {
        if config.target.is_distribution() {
            let prior: BTreeMap<String, f64> = per_map
                .iter()
                .filter(|r| r.method == "class-prior")
                .filter_map(|r| Some((r.test.clone(), r.metrics.get("kl")?)))
                .collect();
            for r in &mut per_map {
                if let (Some(p), Some(kl)) = (prior.get(&r.test), r.metrics.get("kl")) {
                    r.metrics.values.insert(INFO_GAIN.to_string(), p - kl);
                }
            }
        }
        let columns = metric_columns(config.target);
        let (first, second) = paired_metrics(config.target);
        let methods: Vec<String> = config.methods.iter().map(|m| m.label()).collect();
        let rows =
            |m: &str| -> Vec<&MapResult> { per_map.iter().filter(|r| r.method == m).collect() };
        let summary = methods
            .iter()
            .map(|m| {
                let r = rows(m);
                let metrics = columns
                    .iter()
                    .map(|(k, _)| {
                        let v: Vec<f64> = r.iter().filter_map(|x| x.metrics.get(k)).collect();
                        (k.to_string(), summarize(&v))
                    })
                    .collect();
                MethodSummary {
                    method: m.clone(),
                    maps: r.len(),
                    metrics,
                }
            })
            .collect();
        let mut pairwise = Vec::new();
        for (i, a) in methods.iter().enumerate() {
            for b in methods.iter().skip(i + 1) {
                let (mut ka, mut kb, mut ea, mut eb) = (vec![], vec![], vec![], vec![]);
                for ra in rows(a) {
                    let Some(rb) = rows(b).into_iter().find(|r| r.test == ra.test) else {
                        continue;
                    };
                    let pair = |k: &str| Some((ra.metrics.get(k)?, rb.metrics.get(k)?));
                    if let (Some((x, y)), Some((u, v))) = (pair(first), pair(second)) {
                        ka.push(x);
                        kb.push(y);
                        ea.push(u);
                        eb.push(v);
                    }
                }
                let a_wins = ka
                    .iter()
                    .zip(&kb)
                    .filter(|(x, y)| x < y && !same_score(**x, **y))
                    .count();
                let b_wins = ka
                    .iter()
                    .zip(&kb)
                    .filter(|(x, y)| x > y && !same_score(**x, **y))
                    .count();
                let untied = |a: &[f64], b: &[f64]| -> (Vec<f64>, Vec<f64>) {
                    a.iter()
                        .zip(b)
                        .filter(|(x, y)| !same_score(**x, **y))
                        .map(|(x, y)| (*x, *y))
                        .unzip()
                };
                let (ka_p, kb_p) = untied(&ka, &kb);
                let (ea_p, eb_p) = untied(&ea, &eb);
                pairwise.push(Pairwise {
                    a: a.clone(),
                    b: b.clone(),
                    maps: ka.len(),
                    metric: first.to_string(),
                    a_wins,
                    b_wins,
                    ties: ka.len() - a_wins - b_wins,
                    wilcoxon_p: wilcoxon_signed_rank(&ka_p, &kb_p),
                    second_metric: second.to_string(),
                    wilcoxon_p_second: wilcoxon_signed_rank(&ea_p, &eb_p),
                });
            }
        }
        Self {
            config: config.clone(),
            per_map,
            summary,
            pairwise,
        }
    }

    /// Learning curves of the networks: per epoch, the mean over folds of
    /// the training loss, the validation loss and (when selected by it) the
    /// validation KL, the folds that reached the epoch and their mean
    /// cumulative training time. Empty when no network ran.
    pub fn curves_markdown(&self) -> String {
        let mut md = String::new();
        let mut methods: Vec<&str> = Vec::new();
        for r in self.per_map.iter().filter(|r| !r.curve.is_empty()) {
            if !methods.contains(&r.method.as_str()) {
                methods.push(&r.method);
            }
        }
        for m in methods {
            let runs: Vec<&MapResult> = self
                .per_map
                .iter()
                .filter(|r| r.method == m && !r.curve.is_empty())
                .collect();
            let epochs = runs.iter().map(|r| r.curve.len()).max().unwrap_or(0);
            md.push_str(&format!(
                "\n## Learning curve: {m} (mean over the folds that reached each epoch)\n\n\
                 | epoch | folds | train loss | val loss | val KL | minutes |\n\
                 | --- | --- | --- | --- | --- | --- |\n"
            ));
            for e in 0..epochs {
                let at: Vec<&EpochRecord> = runs.iter().filter_map(|r| r.curve.get(e)).collect();
                let n = at.len() as f64;
                let mean =
                    |f: &dyn Fn(&EpochRecord) -> f64| at.iter().map(|r| f(r)).sum::<f64>() / n;
                let kls: Vec<f64> = at.iter().filter_map(|r| r.val_kl).collect();
                let kl = if kls.is_empty() {
                    "-".to_string()
                } else {
                    format!("{:.4}", kls.iter().sum::<f64>() / kls.len() as f64)
                };
                let minutes = runs
                    .iter()
                    .filter(|r| r.curve.len() > e)
                    .map(|r| r.curve[..=e].iter().map(|x| x.seconds).sum::<f64>() / 60.0)
                    .sum::<f64>()
                    / n;
                md.push_str(&format!(
                    "| {} | {} | {:.4} | {:.4} | {kl} | {minutes:.1} |\n",
                    e + 1,
                    at.len(),
                    mean(&|r| r.train_loss),
                    mean(&|r| r.val_loss),
                ));
            }
            let best: Vec<String> = runs
                .iter()
                .map(|r| {
                    if let Some(e) = r.best_epoch {
                        return e.to_string();
                    }
                    let sel = |x: &EpochRecord| x.val_kl.unwrap_or(x.val_loss);
                    let (i, _) =
                        r.curve
                            .iter()
                            .enumerate()
                            .fold((0, f64::INFINITY), |b, (i, x)| {
                                if sel(x) < b.1 {
                                    (i, sel(x))
                                } else {
                                    b
                                }
                            });
                    (i + 1).to_string()
                })
                .collect();
            md.push_str(&format!("\nBest epoch per fold: {}\n", best.join(", ")));
        }
        md
    }

    /// The paper's layout: method x KL / reverse KL / EMD (or the speed
    /// errors), then per-map tables.
    pub fn to_markdown(&self) -> String {
        let target = self.config.target;
        let columns = metric_columns(target);
        let explain = if target.is_distribution() {
            format!(
                "Lower is better, except the information gain: KL(class prior) − KL(method) on \
                 the same map, what a method knows beyond the classes (higher is better, > 0 beats \
                 the class prior). Paper EMD: the paper's 8-bit value histogram distance (ignores \
                 where the mass is); spatial EMD: earth mover's distance in metres ({:?} ground \
                 distance).",
                self.config.ground
            )
        } else {
            "Speed is scored on the cells where the ground truth saw someone pass: mean \
             absolute and root mean squared error (lower is better) and the mean signed error \
             (bias; negative: too slow)."
                .to_string()
        };
        let mut md = format!(
            "# Cross-validation: {} ({} test maps)\n\nMean ± population std over test maps \
             (sample std in report.json). {explain}\n\n",
            target,
            self.config.folds.len(),
        );
        md.push_str(&summary_table_header(target, &[]));
        for s in &self.summary {
            md.push_str(&format!("| {} |\n", s.table_cells(target)));
        }
        let title = |k: &str| {
            columns
                .iter()
                .find(|(key, _)| *key == k)
                .map_or(k.to_string(), |(_, t)| t.to_string())
        };
        if let Some(r) = self.pairwise.first() {
            md.push_str(&format!(
                "\n## Pairwise ({} wins on the common maps; two-sided Wilcoxon signed-rank p)\n\n\
                 | a | b | maps | a wins | b wins | ties | p ({}) | p ({}) |\n\
                 | --- | --- | --- | --- | --- | --- | --- | --- |\n",
                title(&r.metric),
                title(&r.metric),
                title(&r.second_metric)
            ));
        }
        let p = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.4}"));
        for r in &self.pairwise {
            md.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} | {} | {} |\n",
                r.a,
                r.b,
                r.maps,
                r.a_wins,
                r.b_wins,
                r.ties,
                p(r.wilcoxon_p),
                p(r.wilcoxon_p_second)
            ));
        }
        let methods: Vec<&str> = self.summary.iter().map(|s| s.method.as_str()).collect();
        md.push_str(&self.curves_markdown());
        for (key, title) in columns {
            md.push_str(&format!("\n## Per map: {title}\n\n| test map |"));
            for m in &methods {
                md.push_str(&format!(" {m} |"));
            }
            md.push_str("\n| --- |");
            for _ in &methods {
                md.push_str(" --- |");
            }
            md.push('\n');
            for t in &self.config.folds {
                md.push_str(&format!("| {t} |"));
                for m in &methods {
                    let v = self
                        .per_map
                        .iter()
                        .find(|r| &r.test == t && r.method == *m)
                        .and_then(|r| r.metrics.get(key));
                    match v {
                        Some(v) => md.push_str(&format!(" {v:.4} |")),
                        None => md.push_str(" - |"),
                    }
                }
                md.push('\n');
            }
        }
        md
    }
}
