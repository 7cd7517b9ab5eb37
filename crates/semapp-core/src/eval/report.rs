//! Cross-validation reports: `report.json` and `report.md`.
//!
//! `report.json` schema (all metrics: lower is better):
//! ```text
//! {
//!   "config":   the CrossvalConfig (crossval.json),
//!   "per_map":  [{ "test", "method", "train": [..], "val": [..],
//!                  "metrics": { "kl", "reverse_kl", "paper_emd", "spatial_emd_m",
//!                               "spatial_emd_method" }, "seconds" }],
//!   "summary":  [{ "method", "maps", "kl" | "reverse_kl" | "paper_emd" | "spatial_emd_m":
//!                  { "n", "mean", "std_population", "std_sample" } }],
//!   "pairwise": [{ "a", "b", "maps", "a_wins_kl", "b_wins_kl", "ties_kl",
//!                  "wilcoxon_p_kl", "wilcoxon_p_spatial_emd" }]
//! }
//! ```
//! Pairwise rows compare two methods on the maps both finished; a "win" is
//! a strictly lower KL(P‖Q) on a map.

use serde::{Deserialize, Serialize};

use super::crossval::CrossvalConfig;
use super::stats::{summarize, wilcoxon_signed_rank, Summary};
use crate::metrics::Scores;

/// The four metrics of one prediction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetricRow {
    pub kl: f64,
    pub reverse_kl: f64,
    pub paper_emd: f64,
    pub spatial_emd_m: f64,
    pub spatial_emd_method: String,
}

impl From<&Scores> for MetricRow {
    fn from(s: &Scores) -> Self {
        Self {
            kl: s.kl,
            reverse_kl: s.reverse_kl,
            paper_emd: s.paper_emd,
            spatial_emd_m: s.spatial_emd.metres,
            spatial_emd_method: s.spatial_emd.method.to_string(),
        }
    }
}

/// One method on one test map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapResult {
    pub test: String,
    pub method: String,
    pub train: Vec<String>,
    pub val: Vec<String>,
    pub metrics: MetricRow,
    pub seconds: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MethodSummary {
    pub method: String,
    pub maps: usize,
    pub kl: Summary,
    pub reverse_kl: Summary,
    pub paper_emd: Summary,
    pub spatial_emd_m: Summary,
}

impl MethodSummary {
    /// `method | maps | KL | reverse KL | paper EMD | spatial EMD` as markdown
    /// cells (mean ± population std), for every table that lists methods.
    pub fn table_cells(&self) -> String {
        let pm = |s: &Summary| {
            if s.n == 0 {
                "-".to_string()
            } else {
                format!("{:.4} ± {:.4}", s.mean, s.std_population)
            }
        };
        format!(
            "{} | {} | {} | {} | {} | {}",
            self.method,
            self.maps,
            pm(&self.kl),
            pm(&self.reverse_kl),
            pm(&self.paper_emd),
            pm(&self.spatial_emd_m)
        )
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Pairwise {
    pub a: String,
    pub b: String,
    pub maps: usize,
    pub a_wins_kl: usize,
    pub b_wins_kl: usize,
    pub ties_kl: usize,
    pub wilcoxon_p_kl: Option<f64>,
    pub wilcoxon_p_spatial_emd: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CrossvalReport {
    pub config: CrossvalConfig,
    pub per_map: Vec<MapResult>,
    pub summary: Vec<MethodSummary>,
    pub pairwise: Vec<Pairwise>,
}

impl CrossvalReport {
    pub fn build(config: &CrossvalConfig, per_map: Vec<MapResult>) -> Self {
        let methods: Vec<String> = config.methods.iter().map(|m| m.label()).collect();
        let rows =
            |m: &str| -> Vec<&MapResult> { per_map.iter().filter(|r| r.method == m).collect() };
        let summary = methods
            .iter()
            .map(|m| {
                let r = rows(m);
                let col = |f: fn(&MetricRow) -> f64| {
                    summarize(&r.iter().map(|x| f(&x.metrics)).collect::<Vec<_>>())
                };
                MethodSummary {
                    method: m.clone(),
                    maps: r.len(),
                    kl: col(|x| x.kl),
                    reverse_kl: col(|x| x.reverse_kl),
                    paper_emd: col(|x| x.paper_emd),
                    spatial_emd_m: col(|x| x.spatial_emd_m),
                }
            })
            .collect();
        let mut pairwise = Vec::new();
        for (i, a) in methods.iter().enumerate() {
            for b in methods.iter().skip(i + 1) {
                let mut ka = Vec::new();
                let mut kb = Vec::new();
                let mut ea = Vec::new();
                let mut eb = Vec::new();
                for ra in rows(a) {
                    if let Some(rb) = rows(b).into_iter().find(|r| r.test == ra.test) {
                        ka.push(ra.metrics.kl);
                        kb.push(rb.metrics.kl);
                        ea.push(ra.metrics.spatial_emd_m);
                        eb.push(rb.metrics.spatial_emd_m);
                    }
                }
                let a_wins = ka.iter().zip(&kb).filter(|(x, y)| x < y).count();
                let b_wins = ka.iter().zip(&kb).filter(|(x, y)| x > y).count();
                pairwise.push(Pairwise {
                    a: a.clone(),
                    b: b.clone(),
                    maps: ka.len(),
                    a_wins_kl: a_wins,
                    b_wins_kl: b_wins,
                    ties_kl: ka.len() - a_wins - b_wins,
                    wilcoxon_p_kl: wilcoxon_signed_rank(&ka, &kb),
                    wilcoxon_p_spatial_emd: wilcoxon_signed_rank(&ea, &eb),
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

    /// The paper's layout: method x KL / reverse KL / EMD, then per-map tables.
    pub fn to_markdown(&self) -> String {
        let mut md = format!(
            "# Cross-validation: {} ({} test maps)\n\nMean ± population std over test maps \
             (sample std in report.json). Lower is better. Paper EMD: the paper's 8-bit value \
             histogram distance (ignores where the mass is); spatial EMD: earth mover's distance \
             in metres ({:?} ground distance).\n\n",
            self.config.target,
            self.config.folds.len(),
            self.config.ground
        );
        md.push_str("| method | maps | KL(P‖Q) | KL(Q‖P) | paper EMD | spatial EMD (m) |\n");
        md.push_str("| --- | --- | --- | --- | --- | --- |\n");
        for s in &self.summary {
            md.push_str(&format!("| {} |\n", s.table_cells()));
        }
        md.push_str(
            "\n## Pairwise (KL wins on the common maps; two-sided Wilcoxon signed-rank p)\n\n",
        );
        md.push_str("| a | b | maps | a wins | b wins | ties | p (KL) | p (spatial EMD) |\n");
        md.push_str("| --- | --- | --- | --- | --- | --- | --- | --- |\n");
        let p = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.4}"));
        for r in &self.pairwise {
            md.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} | {} | {} |\n",
                r.a,
                r.b,
                r.maps,
                r.a_wins_kl,
                r.b_wins_kl,
                r.ties_kl,
                p(r.wilcoxon_p_kl),
                p(r.wilcoxon_p_spatial_emd)
            ));
        }
        let methods: Vec<&str> = self.summary.iter().map(|s| s.method.as_str()).collect();
        for (title, f) in [
            ("KL(P‖Q)", (|m: &MetricRow| m.kl) as fn(&MetricRow) -> f64),
            ("KL(Q‖P)", |m: &MetricRow| m.reverse_kl),
            ("paper EMD", |m: &MetricRow| m.paper_emd),
            ("spatial EMD (m)", |m: &MetricRow| m.spatial_emd_m),
        ] {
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
                    match self.per_map.iter().find(|r| &r.test == t && r.method == *m) {
                        Some(r) => md.push_str(&format!(" {:.4} |", f(&r.metrics))),
                        None => md.push_str(" - |"),
                    }
                }
                md.push('\n');
            }
        }
        md
    }
}
