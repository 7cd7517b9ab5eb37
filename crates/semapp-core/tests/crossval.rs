//! Cross-validation end to end on tiny synthetic scenes.

mod common;

use burn::prelude::Device;
use common::{stripes, stripes_with_stops};
use semapp_core::baselines::{LogLinearConfig, RouteConfig};
use semapp_core::crops::{CropSampler, Symmetry};
use semapp_core::dataset::Target;
use semapp_core::eval::crossval::{
    fold_split, read_prediction, run_crossval, scene_of, CrossvalConfig, CrossvalObserver,
    GroundDistanceName, GroupBy, Method,
};
use semapp_core::eval::report::INFO_GAIN;
use semapp_core::objective::TargetScale;
use semapp_core::predict::{CORRECTION_WEIGHTS, PRIOR_MIXES};
use semapp_core::train::{Recipe, Selection, TrainObserver};

/// Training seeds burn's process-wide random generator: tests that train
/// must not run at the same time, or they draw from each other's streams.
static RNG_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

struct Quiet;
impl TrainObserver for Quiet {}
impl CrossvalObserver for Quiet {}

fn config() -> CrossvalConfig {
    let short = |kind| Recipe {
        epochs: 2,
        batch_size: 4,
        base_lr: 2e-2,
        warmup_epochs: 1.0,
        patience: 0,
        ..Recipe::for_kind(kind)
    };
    CrossvalConfig {
        methods: vec![
            Method::parse("semapp2", 0.0).unwrap(),
            Method::parse("mae-semapp2", 0.5).unwrap(),
            Method::parse("semapp", 0.0).unwrap(),
            Method::Uniform,
            Method::ClassPrior,
        ],
        target: Target::Occupancy,
        folds: vec!["a".into(), "b".into(), "c".into()],
        val_count: 1,
        seed: 3,
        crop_size: 16,
        patch: 4,
        vit_recipe: short(semapp_core::models::ModelKind::Semapp2),
        cnn_recipe: short(semapp_core::models::ModelKind::Semapp),
        crops: CropSampler {
            size: 16,
            per_scene: 3,
            min_mass: 0.0,
            seed: 1,
        },
        symmetries: vec![Symmetry::Identity],
        val_crops_per_scene: 2,
        target_scale: TargetScale::Max,
        stride: 8,
        ground: GroundDistanceName::Manhattan,
        dataset: String::new(),
        group_by: GroupBy::Map,
        val_group_by: GroupBy::Map,
        loglinear: LogLinearConfig::default(),
        selection: Selection::ValKl,
        cnn_dropout: None,
        vit_dropout: None,
    }
}

#[test]
fn crossval_end_to_end_and_resume() {
    let _serial = RNG_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let scenes = vec![
        stripes("a", 0),
        stripes("b", 3),
        stripes("c", 6),
        stripes("d", 8),
    ];
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config();
    let whole = run_crossval(
        &cfg,
        &scenes,
        &tmp.path().join("whole"),
        Device::flex(),
        &Quiet,
    )
    .unwrap();
    assert_eq!(whole.per_map.len(), 3 * 5);
    assert_eq!(whole.summary.len(), 5);
    assert_eq!(whole.pairwise.len(), 10);
    // The class prior is exact here (stripes have uniform densities): KL ~ 0.
    let cp = whole
        .summary
        .iter()
        .find(|s| s.method == "class-prior")
        .unwrap();
    let kl = cp.get("kl").unwrap();
    assert!(kl.mean.abs() < 1e-6, "{kl:?}");
    let md = std::fs::read_to_string(tmp.path().join("whole/report.md")).unwrap();
    assert!(md.contains("| class-prior | 3 |"), "{md}");
    assert!(tmp
        .path()
        .join("whole/figures/a_semapp2-tiny_vs_truth.png")
        .is_file());

    // Kill after fold "a" (simulated by deleting later results), then resume.
    let part = tmp.path().join("part");
    run_crossval(&cfg, &scenes, &part, Device::flex(), &Quiet).unwrap();
    for t in ["b", "c"] {
        std::fs::remove_dir_all(part.join("folds").join(t)).unwrap();
    }
    let resumed = run_crossval(&cfg, &scenes, &part, Device::flex(), &Quiet).unwrap();
    for (a, b) in whole.per_map.iter().zip(&resumed.per_map) {
        assert_eq!((&a.test, &a.method), (&b.test, &b.method));
        let (ka, kb) = (a.metrics.get("kl").unwrap(), b.metrics.get("kl").unwrap());
        assert!(
            (ka - kb).abs() <= 1e-5 * ka.abs().max(1e-3),
            "{a:?} vs {b:?}"
        );
    }
    // More folds (or methods) may be added to a finished run; only the new
    // pairs are computed.
    let mut more = cfg.clone();
    more.folds.push("d".into());
    let extended = run_crossval(&more, &scenes, &part, Device::flex(), &Quiet).unwrap();
    assert_eq!(extended.per_map.len(), 4 * 5);
    assert_eq!(extended.per_map[..15], resumed.per_map[..]);
    // Another configuration in the same directory is refused, and so is
    // another recipe for a family that already has results ...
    let mut other = cfg.clone();
    other.seed = 4;
    assert!(run_crossval(&other, &scenes, &part, Device::flex(), &Quiet).is_err());
    let mut longer = more.clone();
    longer.vit_recipe.epochs = 3;
    assert!(run_crossval(&longer, &scenes, &part, Device::flex(), &Quiet).is_err());
}

#[test]
fn a_family_without_results_may_get_its_own_recipe() {
    let _serial = RNG_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let scenes = vec![stripes("a", 0), stripes("b", 3), stripes("c", 6)];
    let tmp = tempfile::tempdir().unwrap();
    let mut cfg = config();
    cfg.folds = vec!["a".into()];
    let cnn = Method::parse("semapp", 0.0).unwrap();
    cfg.methods.retain(|m| *m != cnn);
    let first = run_crossval(&cfg, &scenes, tmp.path(), Device::flex(), &Quiet).unwrap();
    // ... but a family with no results yet (here the CNN) may be added with
    // its own recipe; the others' results are kept, and the report records
    // the new recipe.
    let mut with_cnn = cfg.clone();
    with_cnn.methods.push(cnn.clone());
    with_cnn.cnn_recipe.epochs = 1;
    let second = run_crossval(&with_cnn, &scenes, tmp.path(), Device::flex(), &Quiet).unwrap();
    assert_eq!(second.per_map.len(), first.per_map.len() + 1);
    assert_eq!(second.per_map[..first.per_map.len()], first.per_map[..]);
    assert_eq!(second.config.cnn_recipe.epochs, 1);
    let run: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(tmp.path().join("folds/a/semapp-cnn31/config.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(run["recipe"]["epochs"], 1, "{run}");
    // Once it has results, its recipe is fixed.
    with_cnn.cnn_recipe.epochs = 2;
    assert!(run_crossval(&with_cnn, &scenes, tmp.path(), Device::flex(), &Quiet).is_err());
}

/// Each network family trains with the dropout its flag asks for, and runs
/// trained with one dropout are not mixed with another's (the preset's
/// here: the CNN's 0.349, the ViT's none), as runs of another recipe are not.
#[test]
fn networks_train_with_the_dropout_asked_for() {
    let _serial = RNG_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let scenes = vec![stripes("a", 0), stripes("b", 3), stripes("c", 6)];
    for (method, run, asked, message) in [
        ("semapp", "semapp-cnn31", 0.0, ["CNN dropout 0", "0.349"]),
        (
            "semapp2",
            "semapp2-tiny",
            0.25,
            ["ViT dropout 0.25", "--vit-dropout"],
        ),
    ] {
        let tmp = tempfile::tempdir().unwrap();
        let mut cfg = config();
        cfg.folds = vec!["a".into()];
        cfg.methods = vec![Method::parse(method, 0.0).unwrap()];
        cfg.cnn_recipe.epochs = 1;
        cfg.vit_recipe.epochs = 1;
        let set = |cfg: &mut CrossvalConfig, p: Option<f64>| match method {
            "semapp" => cfg.cnn_dropout = p,
            _ => cfg.vit_dropout = p,
        };
        set(&mut cfg, Some(asked));
        run_crossval(&cfg, &scenes, tmp.path(), Device::flex(), &Quiet).unwrap();
        let path = tmp.path().join(format!("folds/a/{run}/config.json"));
        let config: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        assert_eq!(config["model"]["arch"]["dropout"], asked, "{config}");
        set(&mut cfg, None);
        let err = run_crossval(&cfg, &scenes, tmp.path(), Device::flex(), &Quiet).unwrap_err();
        for m in message {
            assert!(err.to_string().contains(m), "{method}: {err}");
        }
    }
}

/// Pavement is walked at 1.4 m/s everywhere, terrain at 0.7 m/s on a
/// third of its cells and never elsewhere.
fn with_speed(name: &str, offset: usize) -> semapp_core::dataset::Scene {
    let mut s = stripes(name, offset);
    let (w, h) = (s.meta.width, s.meta.height);
    let mut speed = semapp_core::grid::Grid::zeros(w, h);
    for i in 0..w * h {
        if s.semantics.channel(0)[i] > 0.5 {
            speed.data_mut()[i] = 1.4;
        } else if i % 3 == 0 {
            speed.data_mut()[i] = 0.7;
        }
    }
    s.speed = Some(speed);
    s
}

#[test]
fn speed_is_scored_in_metres_per_second_where_people_passed() {
    // The class prior is exact on the observed cells, the mean-speed
    // baseline is not.
    let scenes = vec![with_speed("a", 0), with_speed("b", 3), with_speed("c", 6)];
    let tmp = tempfile::tempdir().unwrap();
    let mut cfg = config();
    cfg.target = Target::Speed;
    cfg.methods = vec![Method::Uniform, Method::ClassPrior];
    let report = run_crossval(&cfg, &scenes, tmp.path(), Device::flex(), &Quiet).unwrap();
    let mean = |m: &str, k: &str| {
        report
            .summary
            .iter()
            .find(|s| s.method == m)
            .unwrap()
            .get(k)
            .unwrap()
            .mean
    };
    assert!(mean("class-prior", "speed_mae_mps") < 1e-6);
    assert!(mean("class-prior", "speed_bias_mps").abs() < 1e-6);
    // The median over the training maps' observed cells is one of the two
    // speeds, so the constant is wrong on the cells of the other.
    assert!(mean("uniform", "speed_mae_mps") > 0.1);
    assert!(report.per_map.iter().all(|r| r.metrics.get("kl").is_none()));
    assert_eq!(report.pairwise[0].metric, "speed_mae_mps");
    assert_eq!(report.pairwise[0].b_wins, 3);
    let md = std::fs::read_to_string(tmp.path().join("report.md")).unwrap();
    assert!(md.contains("speed MAE (m/s)"), "{md}");
}

/// Speed networks (the MAE objective, alone or correcting a speed prior)
/// cross-validate beside the speed baselines, and the test map's speed
/// never reaches them; objectives that do not model speed, and choices by
/// KL, are refused before anything is written.
#[test]
fn speed_networks_never_see_the_test_map_speed() {
    let _serial = RNG_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let mut cfg = config();
    cfg.target = Target::Speed;
    cfg.selection = Selection::ValLoss;
    cfg.methods = vec![
        Method::ClassPrior,
        Method::parse("semapp2/mae", 0.0).unwrap(),
        Method::parse("semapp2/mae+class-prior", 0.0).unwrap(),
        Method::parse("semapp2/mae+log-linear", 0.0).unwrap(),
    ];
    cfg.folds = vec!["a".into()];
    cfg.vit_recipe.epochs = 1;
    let scenes = vec![
        with_speed("a", 0),
        with_speed("b", 3),
        with_speed("c", 6),
        with_speed("d", 8),
    ];
    let mut altered = scenes.clone();
    // On "a", pavement is crossed at 2.5 m/s instead.
    for v in altered[0].speed.as_mut().unwrap().data_mut() {
        if *v > 1.0 {
            *v = 2.5;
        }
    }
    let tmp = tempfile::tempdir().unwrap();
    let (one, two) = (tmp.path().join("one"), tmp.path().join("two"));
    let r1 = run_crossval(&cfg, &scenes, &one, Device::flex(), &Quiet).unwrap();
    let r2 = run_crossval(&cfg, &altered, &two, Device::flex(), &Quiet).unwrap();
    for m in &cfg.methods {
        let label = m.label();
        let p1 = read_prediction(&one, "a", &label).unwrap();
        let p2 = read_prediction(&two, "a", &label).unwrap();
        assert_eq!(p1.data(), p2.data(), "{label}: the prediction moved");
        let mae = |r: &semapp_core::eval::report::CrossvalReport| {
            r.per_map
                .iter()
                .find(|x| x.method == label)
                .unwrap()
                .metrics
                .get("speed_mae_mps")
                .unwrap()
        };
        assert!((mae(&r1) - mae(&r2)).abs() > 1e-3, "{label}");
    }
    let run = one.join("folds/a/semapp2-tiny-mae-ll");
    assert!(run.join("prior.json").is_file());
    // The report's best epoch is the run's (0 when the prior was kept).
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("state.json")).unwrap()).unwrap();
    let result = r1
        .per_map
        .iter()
        .find(|r| r.method == "semapp2-tiny-mae-ll")
        .unwrap();
    assert_eq!(
        result.best_epoch,
        state["best_epoch"].as_u64().map(|e| e as usize)
    );
    assert!(r1
        .to_markdown()
        .contains(&format!("Best epoch per fold: {}\n", state["best_epoch"])));
    for (target, method) in [
        (Target::Speed, "semapp2/poisson+log-linear"),
        (Target::Speed, "semapp2/mae+log-linear@shrink"),
        (Target::Speed, "semapp2/mae+class-prior@mix"),
        (Target::Occupancy, "semapp2/mae"),
    ] {
        let mut bad = cfg.clone();
        bad.target = target;
        bad.methods = vec![Method::ClassPrior, Method::parse(method, 0.0).unwrap()];
        let out = tmp.path().join("refused");
        let err = run_crossval(&bad, &scenes, &out, Device::flex(), &Quiet).unwrap_err();
        assert!(!out.exists(), "{method} on {target}: {err}");
    }
}

/// Nothing about a test map but its semantics reaches what is fitted for
/// its fold: replacing its ground truth changes no method's prediction of
/// it (baselines, and a network correcting a prior refitted in the fold).
#[test]
fn test_map_ground_truth_never_reaches_a_prediction() {
    let _serial = RNG_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let mut cfg = config();
    cfg.methods = vec![
        Method::ClassPrior,
        Method::LogLinear,
        Method::parse("semapp2/poisson+log-linear", 0.0).unwrap(),
        Method::parse("semapp/poisson+class-prior", 0.0).unwrap(),
        // Each training map's own refitted prior: fitted on training maps too.
        Method::parse("semapp2/poisson+log-linear@xfit", 0.0).unwrap(),
    ];
    cfg.folds = vec!["a".into()];
    cfg.vit_recipe.epochs = 1;
    cfg.cnn_recipe.epochs = 1;
    // Route features fit one more class prior in the fold: it must not see "a" either.
    cfg.loglinear.routes = Some(RouteConfig::default());
    let scenes = vec![
        stripes("a", 0),
        stripes("b", 3),
        stripes("c", 6),
        stripes("d", 8),
    ];
    let mut altered = scenes.clone();
    // Everyone walks on the terrain of "a" instead.
    off_the_paths(altered[0].occupancy.as_mut().unwrap(), &scenes[0]);
    let tmp = tempfile::tempdir().unwrap();
    let (one, two) = (tmp.path().join("one"), tmp.path().join("two"));
    let r1 = run_crossval(&cfg, &scenes, &one, Device::flex(), &Quiet).unwrap();
    let r2 = run_crossval(&cfg, &altered, &two, Device::flex(), &Quiet).unwrap();
    // The networks' learning curves reach the report, validation KL included.
    let curve = &r1
        .per_map
        .iter()
        .find(|r| r.method == "semapp2-tiny-poisson-ll")
        .unwrap()
        .curve;
    assert_eq!(curve.len(), 1);
    assert!(curve[0].val_kl.is_some());
    // The cross-fitted run kept one prior per training map (per target).
    let xfit = one.join("folds/a/semapp2-tiny-poisson-ll-xfit");
    let per_map: Vec<Vec<serde_json::Value>> =
        serde_json::from_str(&std::fs::read_to_string(xfit.join("prior-cross-fit.json")).unwrap())
            .unwrap();
    let run: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(xfit.join("config.json")).unwrap()).unwrap();
    assert_eq!(per_map.len(), run["train_scenes"].as_array().unwrap().len());
    assert!(per_map.iter().all(|p| p.len() == 1));
    assert_eq!(run["cross_fit_prior"], "map");
    assert!(r1
        .to_markdown()
        .contains("Learning curve: semapp2-tiny-poisson-ll"));
    for m in &cfg.methods {
        let label = m.label();
        let p1 = read_prediction(&one, "a", &label).unwrap();
        let p2 = read_prediction(&two, "a", &label).unwrap();
        assert_eq!(p1.data(), p2.data(), "{label}: the prediction moved");
        let kl = |r: &semapp_core::eval::report::CrossvalReport| {
            r.per_map
                .iter()
                .find(|x| x.method == label)
                .unwrap()
                .metrics
                .get("kl")
                .unwrap()
        };
        // The scores did see the change (the test is not vacuous).
        assert!((kl(&r1) - kl(&r2)).abs() > 1e-3, "{label}");
    }
}

/// Moves a ground-truth distribution of `scene` off its paths: spread
/// evenly over the terrain instead.
fn off_the_paths(g: &mut semapp_core::grid::Grid, scene: &semapp_core::dataset::Scene) {
    for (v, &pave) in g.data_mut().iter_mut().zip(scene.semantics.channel(0)) {
        *v = if pave > 0.5 { 0.0 } else { 1.0 };
    }
    g.normalize_sum();
}

/// Six maps of three places: p (three views), q (two) and r (one).
fn three_places() -> Vec<semapp_core::dataset::Scene> {
    ["p0", "p1", "p2", "q0", "q1", "r0"]
        .iter()
        .enumerate()
        .map(|(i, n)| stripes(n, i))
        .collect()
}

#[test]
fn scene_grouping_keeps_sibling_views_out_of_training() {
    assert_eq!(scene_of("stanford_coupa3"), "stanford_coupa");
    assert_eq!(scene_of("stanford_gates12"), "stanford_gates");
    assert_eq!(scene_of("plaza"), "plaza");
    assert_eq!(scene_of("42"), "42");
    let scenes = three_places();
    let mut cfg = config();
    cfg.val_count = 1;
    let (train, val) = fold_split(&cfg, &scenes, "p1");
    assert_eq!(train.len() + val.len(), 5);
    cfg.group_by = GroupBy::Scene;
    let (train, val) = fold_split(&cfg, &scenes, "p1");
    let used: Vec<&String> = train.iter().chain(&val).collect();
    assert_eq!(used.len(), 3, "{used:?}");
    assert!(used.iter().all(|n| !n.starts_with('p')), "{used:?}");
}

/// Validation by scene takes whole places that fit in the validation count,
/// so that no validation map shares its place with a training map; a fold
/// with no such place is refused before anything trains.
#[test]
fn validation_by_scene_takes_whole_places() {
    let scenes = three_places();
    let mut cfg = config();
    cfg.val_group_by = GroupBy::Scene;
    cfg.val_count = 2;
    // p has three maps: only q fits two, whatever the draw.
    for seed in 0..8 {
        cfg.seed = seed;
        let (train, mut val) = fold_split(&cfg, &scenes, "r0");
        val.sort();
        assert_eq!(val, ["q0", "q1"], "seed {seed}");
        assert_eq!(train, ["p0", "p1", "p2"], "seed {seed}");
    }
    // Three: p or q, whichever the draw meets first, never a part of one.
    let mut seen = std::collections::BTreeSet::new();
    cfg.val_count = 3;
    for seed in 0..16 {
        cfg.seed = seed;
        let (train, mut val) = fold_split(&cfg, &scenes, "r0");
        val.sort();
        assert!(val == ["p0", "p1", "p2"] || val == ["q0", "q1"], "{val:?}");
        assert!(train
            .iter()
            .all(|t| val.iter().all(|v| scene_of(t) != scene_of(v))));
        assert_eq!(train.len() + val.len(), 5);
        seen.insert(val.len());
    }
    assert_eq!(seen.len(), 2, "16 seeds draw both places");
    // By map, the same draw as before validation by scene existed: the
    // first val_count maps of the shuffled pool.
    cfg.val_group_by = GroupBy::Map;
    let (train, val) = fold_split(&cfg, &scenes, "r0");
    assert_eq!(val.len(), 3);
    assert_eq!(train.len(), 2);
    // No place of one map: nothing to validate on, refused.
    cfg.val_group_by = GroupBy::Scene;
    cfg.val_count = 1;
    cfg.folds = vec!["r0".into()];
    let tmp = tempfile::tempdir().unwrap();
    let err = run_crossval(&cfg, &scenes, tmp.path(), Device::flex(), &Quiet).unwrap_err();
    assert!(
        err.to_string().contains("no place of at most 1 maps"),
        "{err}"
    );
    assert!(
        !tmp.path().join("crossval.json").exists(),
        "nothing written"
    );
}

/// A cross-fitted prior gives each training map the prior fitted without
/// it (by map) or without every map of its place (by scene), and refuses a
/// map whose place is all there is.
#[test]
fn cross_fitted_priors_leave_each_map_or_its_place_out() {
    use semapp_core::baselines::{NetworkPrior, PriorKind};
    let scenes: Vec<_> = ["p0", "p1", "q0", "r0"]
        .iter()
        .enumerate()
        .map(|(i, n)| stripes(n, 2 * i))
        .collect();
    let refs: Vec<&semapp_core::dataset::Scene> = scenes.iter().collect();
    let ll = LogLinearConfig::default();
    let probe = stripes("probe", 5);
    let fit = |names: &[&str]| {
        let part: Vec<_> = refs
            .iter()
            .filter(|s| names.contains(&s.meta.name.as_str()))
            .copied()
            .collect();
        NetworkPrior::fit(PriorKind::LogLinear, &part, Target::Occupancy, &ll)
            .unwrap()
            .distribution(&probe)
            .unwrap()
    };
    for (by, rest) in [
        (
            GroupBy::Map,
            [
                &["p1", "q0", "r0"][..],
                &["p0", "q0", "r0"],
                &["p0", "p1", "r0"],
                &["p0", "p1", "q0"],
            ],
        ),
        (
            GroupBy::Scene,
            [
                &["q0", "r0"][..],
                &["q0", "r0"],
                &["p0", "p1", "r0"],
                &["p0", "p1", "q0"],
            ],
        ),
    ] {
        let priors =
            NetworkPrior::cross_fitted(PriorKind::LogLinear, &refs, Target::Occupancy, &ll, by)
                .unwrap();
        assert_eq!(priors.len(), scenes.len());
        for (p, names) in priors.iter().zip(rest) {
            assert_eq!(
                p.distribution(&probe).unwrap().data(),
                fit(names).data(),
                "{by:?} {names:?}"
            );
        }
    }
    // Different maps get different priors (the check above is not vacuous).
    assert_ne!(fit(&["q0", "r0"]).data(), fit(&["p0", "p1", "r0"]).data());
    let one_place = &refs[..2];
    let err = NetworkPrior::cross_fitted(
        PriorKind::ClassPrior,
        one_place,
        Target::Occupancy,
        &ll,
        GroupBy::Scene,
    )
    .unwrap_err();
    assert!(err.to_string().contains("p0"), "{err}");
}

#[test]
fn reports_give_the_information_gain_over_the_class_prior() {
    let mut cfg = config();
    cfg.methods = vec![Method::Uniform, Method::ClassPrior, Method::LogLinear];
    let scenes = vec![stripes("a", 0), stripes("b", 3), stripes("c", 6)];
    let tmp = tempfile::tempdir().unwrap();
    let report = run_crossval(&cfg, &scenes, tmp.path(), Device::flex(), &Quiet).unwrap();
    for r in &report.per_map {
        let cp = report
            .per_map
            .iter()
            .find(|x| x.test == r.test && x.method == "class-prior")
            .unwrap();
        let want = cp.metrics.get("kl").unwrap() - r.metrics.get("kl").unwrap();
        assert_eq!(
            r.metrics.get(INFO_GAIN),
            Some(want),
            "{} {}",
            r.test,
            r.method
        );
    }
    let md = std::fs::read_to_string(tmp.path().join("report.md")).unwrap();
    assert!(md.contains("info gain (nats)"), "{md}");
}

/// Scores equal up to the rounding of f32 predictions are ties, not wins,
/// and stay out of the signed-rank test: a network that kept its prior
/// must not win a map by 1e-9 m/s.
#[test]
fn pairwise_wins_ignore_rounding() {
    use semapp_core::eval::report::{CrossvalReport, MapResult, MetricRow};
    let mut cfg = config();
    cfg.target = Target::Speed;
    cfg.methods = vec![Method::ClassPrior, Method::LogLinear];
    let result = |test: &str, method: &str, mae: f64| MapResult {
        test: test.into(),
        method: method.into(),
        train: vec![],
        val: vec![],
        metrics: MetricRow {
            spatial_emd_method: None,
            values: [("speed_mae_mps", mae), ("speed_rmse_mps", mae)]
                .into_iter()
                .map(|(k, v)| (k.to_string(), v))
                .collect(),
        },
        seconds: 0.0,
        curve: vec![],
        best_epoch: None,
        correction_weights: vec![],
        prior_mixes: vec![],
    };
    // Map a: equal to 1e-9 (a tie); b: class prior better; c, d: log-linear better.
    let scores = [
        ("a", 0.5, 0.5 + 1e-9),
        ("b", 0.4, 0.6),
        ("c", 0.9, 0.6),
        ("d", 1.0, 0.2),
    ];
    let mut results = Vec::new();
    for (t, cp, ll) in scores {
        results.push(result(t, "class-prior", cp));
        results.push(result(t, "log-linear", ll));
    }
    let report = CrossvalReport::build(&cfg, results);
    let row = &report.pairwise[0];
    assert_eq!((row.a_wins, row.b_wins, row.ties), (1, 2, 1));
    // The exact test over the three untied maps: ranks 1 (b), 2 (c), 3 (d)
    // with signs -, +, +, the smaller rank sum 1; 4 of the 8 sign patterns
    // have a smaller sum of at most 1 (with map a as rank 1 it would be 10
    // of 16).
    assert_eq!(row.wilcoxon_p, Some(0.5));
}

#[test]
fn methods_name_their_objective() {
    let label = |s: &str| Method::parse(s, 0.75).unwrap().label();
    assert_eq!(label("semapp2"), "semapp2-tiny");
    assert_eq!(label("semapp2/paper"), "semapp2-tiny");
    assert_eq!(label("semapp2:small/poisson"), "semapp2-small-poisson");
    assert_eq!(
        label("mae-semapp2/poisson+class-prior"),
        "mae-semapp2-tiny-m75-poisson-cp"
    );
    assert_eq!(
        label("semapp/poisson+log-linear"),
        "semapp-cnn31-poisson-ll"
    );
    assert_eq!(label("semapp2/mae"), "semapp2-tiny-mae");
    assert_eq!(label("semapp/mae+class-prior"), "semapp-cnn31-mae-cp");
    assert_eq!(
        label("semapp2/mae+log-linear@ens2"),
        "semapp2-tiny-mae-ll-ens2"
    );
    assert_eq!(label("log-linear"), "log-linear");
    // Stitching, ensembles and seeds: new labels over the same training runs.
    assert_eq!(
        label("semapp2/poisson+log-linear@tta@taper@ens3"),
        "semapp2-tiny-poisson-ll-tta-taper-ens3"
    );
    let ens = Method::parse("semapp2/poisson@ens3@tta", 0.0).unwrap();
    assert_eq!(
        (0..3).map(|k| ens.run_label(k)).collect::<Vec<_>>(),
        [
            "semapp2-tiny-poisson",
            "semapp2-tiny-poisson-seed1",
            "semapp2-tiny-poisson-seed2"
        ]
    );
    let second = Method::parse("semapp2/poisson@seed1", 0.0).unwrap();
    assert_eq!(second.label(), "semapp2-tiny-poisson-seed1");
    assert_eq!(second.run_label(0), ens.run_label(1));
    // Pretrained starts train their own runs, named after the weights' run.
    let pre = Method::parse("semapp2/poisson+log-linear@init=runs/sim-pre", 0.0).unwrap();
    assert_eq!(pre.label(), "semapp2-tiny-poisson-ll-init-sim-pre");
    let same = Method::parse("semapp2/poisson+log-linear@init=runs/sim-pre/best.bpk", 0.0);
    assert_eq!(
        same.unwrap().run_label(1),
        "semapp2-tiny-poisson-ll-init-sim-pre-seed1"
    );
    // A correction weight chosen on validation maps predicts with the
    // network's own runs.
    let shrunk = Method::parse("semapp2/poisson+log-linear@ens2@shrink", 0.0).unwrap();
    assert_eq!(shrunk.label(), "semapp2-tiny-poisson-ll-ens2-shrink");
    assert_eq!(shrunk.run_label(1), "semapp2-tiny-poisson-ll-seed1");
    // Cross-fitted priors train their own runs.
    let mixed = Method::parse("semapp2/poisson+log-linear@mix@ens2@shrink", 0.0).unwrap();
    assert_eq!(mixed.label(), "semapp2-tiny-poisson-ll-ens2-shrink-mix");
    assert_eq!(mixed.run_label(1), shrunk.run_label(1));
    let xfit = Method::parse("semapp2/poisson+log-linear@xfit@ens2@shrink", 0.0).unwrap();
    assert_eq!(xfit.label(), "semapp2-tiny-poisson-ll-xfit-ens2-shrink");
    assert_eq!(xfit.run_label(1), "semapp2-tiny-poisson-ll-xfit-seed1");
    for bad in [
        "semapp2@xfit",
        "uniform@xfit",
        "semapp2@shrink",
        "semapp2/poisson@shrink",
        "log-linear@shrink",
        "semapp2@mix",
        "semapp2/poisson@mix",
        "class-prior@mix",
        "semapp2@init=",
        "class-prior@init=runs/x",
        "semapp2@ens1",
        "semapp2@ens",
        "semapp2@tta2",
        "semapp2@seed",
        "class-prior@tta",
        "log-linear@ens2",
        "semapp2/mse",
        "semapp2/poisson+uniform",
        "semapp2/poisson+",
        "semapp2/mae@shrink",
        "semapp2/mae+",
        "lstm",
    ] {
        assert!(Method::parse(bad, 0.0).is_err(), "{bad}");
    }
}

/// The training runs in a fold's directory, by name.
fn run_dirs(fold: &std::path::Path) -> Vec<String> {
    let mut runs: Vec<String> = std::fs::read_dir(fold)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.path().is_dir())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    runs.sort();
    runs
}

/// An ensemble trains its members beside the single network (member 0 is
/// the single network's run) and predicts the mean of their distributions;
/// its members, scored on their own, reuse those runs without training.
#[test]
fn an_ensemble_averages_its_members_and_shares_their_runs() {
    let _serial = RNG_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let mut cfg = config();
    cfg.methods = vec![
        Method::parse("semapp2/poisson+log-linear@ens2", 0.0).unwrap(),
        Method::parse("semapp2/poisson+log-linear", 0.0).unwrap(),
        Method::parse("semapp2/poisson+log-linear@seed1", 0.0).unwrap(),
        Method::parse("semapp2/poisson+log-linear@ens2@shrink", 0.0).unwrap(),
        Method::parse("semapp2/poisson+log-linear@ens2@mix", 0.0).unwrap(),
    ];
    cfg.folds = vec!["a".into()];
    // Members must move away from the prior they all start at: no warm-up
    // (its first step runs at rate 0), and no selection that may keep it.
    cfg.vit_recipe.warmup_epochs = 0.0;
    cfg.vit_recipe.epochs = 1;
    cfg.selection = Selection::ValLoss;
    let scenes = vec![stripes("a", 0), stripes("b", 3), stripes("c", 6)];
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("ens");
    let report = run_crossval(&cfg, &scenes, &out, Device::flex(), &Quiet).unwrap();
    let fold = out.join("folds/a");
    assert_eq!(
        run_dirs(&fold),
        ["semapp2-tiny-poisson-ll", "semapp2-tiny-poisson-ll-seed1"]
    );
    let read = |label: &str| read_prediction(&out, "a", label).unwrap();
    let ens = read("semapp2-tiny-poisson-ll-ens2");
    let (m0, m1) = (
        read("semapp2-tiny-poisson-ll"),
        read("semapp2-tiny-poisson-ll-seed1"),
    );
    assert!((ens.sum() - 1.0).abs() < 1e-4);
    let mut apart = 0f32;
    for ((e, a), b) in ens.data().iter().zip(m0.data()).zip(m1.data()) {
        assert!((e - (a + b) / 2.0).abs() < 1e-6, "{e} vs ({a} + {b}) / 2");
        apart = apart.max((a - b).abs());
    }
    assert!(apart > 1e-6, "both members predict the same map");
    // Only the ensemble trained (twice); the members' results took no training.
    let seconds = |m: &str| {
        report
            .per_map
            .iter()
            .find(|r| r.method == m)
            .unwrap()
            .seconds
    };
    assert!(seconds("semapp2-tiny-poisson-ll") < seconds("semapp2-tiny-poisson-ll-ens2"));
    // The shrunk ensemble chose one weight per member on the validation
    // maps, from the runs above (no other run directory was made: see the
    // listing above).
    let shrunk = report
        .per_map
        .iter()
        .find(|r| r.method == "semapp2-tiny-poisson-ll-ens2-shrink")
        .unwrap();
    assert_eq!(shrunk.correction_weights.len(), 2);
    for w in &shrunk.correction_weights {
        assert!(CORRECTION_WEIGHTS.contains(w), "{w}");
    }
    assert!(shrunk.seconds < seconds("semapp2-tiny-poisson-ll-ens2"));
    assert!((read("semapp2-tiny-poisson-ll-ens2-shrink").sum() - 1.0).abs() < 1e-4);
    // So did the mixed one: one prior share per member, no weight.
    let mixed = report
        .per_map
        .iter()
        .find(|r| r.method == "semapp2-tiny-poisson-ll-ens2-mix")
        .unwrap();
    assert_eq!(mixed.prior_mixes.len(), 2);
    assert!(mixed.correction_weights.is_empty());
    for a in &mixed.prior_mixes {
        assert!(PRIOR_MIXES.contains(a), "{a}");
    }
    assert!(mixed.seconds < seconds("semapp2-tiny-poisson-ll-ens2"));
    assert!((read("semapp2-tiny-poisson-ll-ens2-mix").sum() - 1.0).abs() < 1e-4);
}

/// Folds run as separate tasks into one directory (as a Slurm array does),
/// at the same time, merge into the report one sequential run writes; a
/// fold another task holds is refused, and a merge names what is missing.
#[test]
fn concurrent_fold_tasks_merge_into_the_sequential_report() {
    use semapp_core::eval::crossval::{merge_report, run_fold};
    let mut cfg = config();
    cfg.methods = vec![Method::Uniform, Method::ClassPrior, Method::LogLinear];
    cfg.folds = vec!["a".into(), "b".into(), "c".into(), "d".into()];
    let scenes = vec![
        stripes("a", 0),
        stripes("b", 3),
        stripes("c", 6),
        stripes("d", 8),
    ];
    let tmp = tempfile::tempdir().unwrap();
    let whole = run_crossval(
        &cfg,
        &scenes,
        &tmp.path().join("whole"),
        Device::flex(),
        &Quiet,
    )
    .unwrap();
    let shared = tmp.path().join("shared");
    run_fold(&cfg, &scenes, &shared, 0, Device::flex(), &Quiet).unwrap();
    let e = merge_report(&shared, false).unwrap_err().to_string();
    assert!(e.contains("9 of 12") && e.contains("b/uniform"), "{e}");
    assert_eq!(merge_report(&shared, true).unwrap().per_map.len(), 3);
    // Fold 1 is held by "another task": refused, nothing written for it.
    let fold_dir = shared.join("folds/b");
    std::fs::create_dir_all(&fold_dir).unwrap();
    let held = std::fs::File::create(fold_dir.join(".lock")).unwrap();
    held.lock().unwrap();
    let e = run_fold(&cfg, &scenes, &shared, 1, Device::flex(), &Quiet)
        .unwrap_err()
        .to_string();
    assert!(e.contains("another process"), "{e}");
    drop(held);
    std::thread::scope(|s| {
        for i in 1..4 {
            let (cfg, scenes, shared) = (&cfg, &scenes, &shared);
            s.spawn(move || run_fold(cfg, scenes, shared, i, Device::flex(), &Quiet).unwrap());
        }
    });
    let merged = merge_report(&shared, false).unwrap();
    let key = |r: &semapp_core::eval::report::CrossvalReport| {
        r.per_map
            .iter()
            .map(|m| (m.test.clone(), m.method.clone(), format!("{:?}", m.metrics)))
            .collect::<Vec<_>>()
    };
    assert_eq!(key(&merged), key(&whole));
    assert_eq!(
        format!("{:?}", merged.summary),
        format!("{:?}", whole.summary)
    );
    assert!(run_fold(&cfg, &scenes, &shared, 4, Device::flex(), &Quiet).is_err());
}

#[test]
fn the_epoch_selection_binds_only_the_poisson_networks_already_run() {
    let _serial = RNG_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let scenes = vec![stripes("a", 0), stripes("b", 3), stripes("c", 6)];
    let mut cfg = config();
    cfg.folds = vec!["a".into()];
    cfg.vit_recipe.epochs = 1;
    // The paper's objective chooses by validation loss whatever is asked,
    // so a folder of its runs resumes under either selection.
    let paper = tempfile::tempdir().unwrap();
    cfg.methods = vec![Method::parse("semapp2", 0.0).unwrap(), Method::Uniform];
    cfg.selection = Selection::ValLoss;
    run_crossval(&cfg, &scenes, paper.path(), Device::flex(), &Quiet).unwrap();
    cfg.selection = Selection::ValKl;
    run_crossval(&cfg, &scenes, paper.path(), Device::flex(), &Quiet).unwrap();
    // A Poisson network's epoch was chosen by it: another selection is
    // refused, for the folder and for the network's own run.
    let poisson = tempfile::tempdir().unwrap();
    cfg.methods = vec![Method::parse("semapp2/poisson+class-prior", 0.0).unwrap()];
    run_crossval(&cfg, &scenes, poisson.path(), Device::flex(), &Quiet).unwrap();
    let run: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(
            poisson
                .path()
                .join("folds/a/semapp2-tiny-poisson-cp/config.json"),
        )
        .unwrap(),
    )
    .unwrap();
    assert_eq!(run["selection"], "val_kl", "{run}");
    cfg.selection = Selection::ValLoss;
    let err = run_crossval(&cfg, &scenes, poisson.path(), Device::flex(), &Quiet).unwrap_err();
    assert!(err.to_string().contains("another configuration"), "{err}");
    assert!(
        err.to_string()
            .contains(r#"selection: "val_kl" there, "val_loss" here"#),
        "{err}"
    );
    // Joining the paper's folder, the Poisson network's run is checked too.
    cfg.methods = vec![Method::parse("semapp2/poisson+class-prior", 0.0).unwrap()];
    std::fs::create_dir_all(paper.path().join("folds/a")).unwrap();
    copy_dir(
        &poisson.path().join("folds/a/semapp2-tiny-poisson-cp"),
        &paper.path().join("folds/a/semapp2-tiny-poisson-cp"),
    );
    let err = run_crossval(&cfg, &scenes, paper.path(), Device::flex(), &Quiet).unwrap_err();
    assert!(
        err.to_string()
            .contains("chose its best epoch by validation KL")
            && err.to_string().contains("this command: by validation loss"),
        "{err}"
    );
}

fn copy_dir(from: &std::path::Path, to: &std::path::Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_file() {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}

/// `blend(A,B)` is the cell-by-cell mean of A's and B's predictions on each
/// test map, so (KL being convex in the prediction) it scores at most their
/// mean KL; it runs after its parts, and refuses to mix what it cannot read.
#[test]
fn a_blend_is_the_mean_of_its_parts_predictions() {
    let blend = Method::parse("blend(class-prior, log-linear)", 0.0).unwrap();
    assert_eq!(blend.label(), "blend-class-prior-and-log-linear");
    let mut cfg = config();
    cfg.methods = vec![Method::ClassPrior, Method::LogLinear, blend.clone()];
    let scenes = vec![stripes("a", 0), stripes("b", 3), stripes("c", 6)];
    let tmp = tempfile::tempdir().unwrap();
    let report = run_crossval(&cfg, &scenes, tmp.path(), Device::flex(), &Quiet).unwrap();
    let kl = |test: &str, method: &str| {
        let r = report
            .per_map
            .iter()
            .find(|r| r.test == test && r.method == method);
        r.unwrap().metrics.get("kl").unwrap()
    };
    let mut differ = false;
    for test in &cfg.folds {
        let read = |label: &str| read_prediction(tmp.path(), test, label).unwrap();
        let (cp, ll, mixed) = (
            read("class-prior"),
            read("log-linear"),
            read(&blend.label()),
        );
        for ((a, b), m) in cp.data().iter().zip(ll.data()).zip(mixed.data()) {
            assert!(
                (m - 0.5 * (a + b)).abs() <= 1e-6 * (a + b).max(1e-9),
                "{test}"
            );
            differ |= (a - b).abs() > 1e-6 * (a + b);
        }
        let parts_mean = 0.5 * (kl(test, "class-prior") + kl(test, "log-linear"));
        assert!(kl(test, &blend.label()) <= parts_mean + 1e-6, "{test}");
    }
    assert!(
        differ,
        "the two parts predict the same: the test shows nothing"
    );

    // A part's result kept without its prediction: the blend says so.
    std::fs::remove_file(tmp.path().join("folds/a/class-prior.npy")).unwrap();
    std::fs::remove_file(tmp.path().join(format!("folds/a/{}.json", blend.label()))).unwrap();
    let err = run_crossval(&cfg, &scenes, tmp.path(), Device::flex(), &Quiet).unwrap_err();
    assert!(err.to_string().contains("fresh --out"), "{err}");

    // Its parts must run before it.
    cfg.methods = vec![blend, Method::ClassPrior, Method::LogLinear];
    let other = tempfile::tempdir().unwrap();
    let err = run_crossval(&cfg, &scenes, other.path(), Device::flex(), &Quiet).unwrap_err();
    assert!(err.to_string().contains("before the blend"), "{err}");
}

#[test]
fn blends_that_do_not_parse_say_why() {
    for (spec, why) in [
        ("blend(class-prior)", "at least two"),
        ("blend(class-prior,log-linear", "parentheses"),
        ("blend(class-prior,blend(uniform,log-linear))", "not blends"),
        ("blend(log-linear,log-linear)", "twice"),
        ("blend(log-linear,semapp3)", "semapp3"),
    ] {
        let err = Method::parse(spec, 0.0).unwrap_err().to_string();
        assert!(err.contains(why), "{spec}: {err}");
    }
    let parts = semapp_core::eval::crossval::split_methods(
        " uniform, blend(semapp2/poisson+log-linear@tta, semapp:cnn31) ,log-linear,",
    );
    assert_eq!(
        parts,
        [
            "uniform",
            "blend(semapp2/poisson+log-linear@tta, semapp:cnn31)",
            "log-linear"
        ]
    );
    let blend = Method::parse(&parts[1], 0.0).unwrap();
    let Method::Blend { parts: inner } = &blend else {
        panic!("{blend:?}")
    };
    assert_eq!(inner.len(), 2);
    assert!(blend
        .label()
        .starts_with("blend-semapp2-tiny-poisson-ll-tta-and-semapp-"));
}

/// A folder run on a dataset at another path (or with other flags) is
/// refused with the fields that differ, not only "another configuration".
#[test]
fn a_refused_resume_names_what_differs() {
    let scenes = vec![stripes("a", 0), stripes("b", 3), stripes("c", 6)];
    let mut cfg = config();
    cfg.methods = vec![Method::Uniform, Method::ClassPrior];
    cfg.dataset = "/old/data/sdd5".into();
    let tmp = tempfile::tempdir().unwrap();
    run_crossval(&cfg, &scenes, tmp.path(), Device::flex(), &Quiet).unwrap();
    cfg.dataset = "data/sdd5".into();
    cfg.stride += 8;
    let err = run_crossval(&cfg, &scenes, tmp.path(), Device::flex(), &Quiet)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains(r#"dataset: "/old/data/sdd5" there, "data/sdd5" here"#),
        "{err}"
    );
    assert!(err.contains("stride: 8 there, 16 here"), "{err}");
    assert!(!err.contains("seed"), "only the differing fields: {err}");
}

#[test]
fn a_network_that_also_learns_stops_is_scored_on_its_target() {
    use semapp_core::predict::Predictor;
    let _serial = RNG_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let joint = Method::parse("semapp2/poisson+log-linear@also=stops", 0.0).unwrap();
    assert_eq!(joint.label(), "semapp2-tiny-poisson-ll-also-stops");
    assert_eq!(
        joint.run_label(1),
        "semapp2-tiny-poisson-ll-also-stops-seed1"
    );
    let mut cfg = config();
    cfg.methods = vec![Method::LogLinear, joint.clone()];
    cfg.folds = vec!["a".into()];
    cfg.vit_recipe.epochs = 1;
    // Its best epoch by the scored head alone.
    cfg.selection = Selection::ValKlFirst;
    let scenes: Vec<_> = [("a", 0), ("b", 3), ("c", 6), ("d", 8)]
        .into_iter()
        .map(|(n, o)| stripes_with_stops(n, o))
        .collect();
    // The test map's stops move off its paths: nothing of them may reach
    // its prediction (the other heads' truth of a test map is no input).
    let mut altered = scenes.clone();
    off_the_paths(altered[0].stops.as_mut().unwrap(), &scenes[0]);
    let tmp = tempfile::tempdir().unwrap();
    let (one, two) = (tmp.path().join("one"), tmp.path().join("two"));
    run_crossval(&cfg, &scenes, &one, Device::flex(), &Quiet).unwrap();
    run_crossval(&cfg, &altered, &two, Device::flex(), &Quiet).unwrap();
    let saved = read_prediction(&one, "a", &joint.label()).unwrap();
    assert_eq!(
        saved.data(),
        read_prediction(&two, "a", &joint.label()).unwrap().data()
    );

    // One network with a head per target, the scored target's first; the
    // score is that head's map, not the stops head's.
    let run_dir = one.join("folds/a").join(joint.run_label(0));
    let run: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("config.json")).unwrap())
            .unwrap();
    assert_eq!(
        run["model"]["targets"],
        serde_json::json!(["occupancy", "stops"])
    );
    assert_eq!(run["selection"], "val_kl_first");
    let predictor = Predictor::load(&run_dir, false, Device::flex()).unwrap();
    let windows = predictor.scene_windows(&scenes[0], cfg.stride).unwrap();
    let (heads, _) = predictor.predict_scene(&scenes[0], &windows, 32).unwrap();
    assert_eq!(heads.len(), 2);
    assert_eq!(heads[0].data(), saved.data());
    let apart: f32 = heads[0]
        .data()
        .iter()
        .zip(heads[1].data())
        .map(|(a, b)| (a - b).abs())
        .sum();
    assert!(apart > 0.1, "the two heads predict the same map ({apart})");
}

#[test]
fn networks_asked_to_learn_more_targets_say_what_is_wrong() {
    let err = |spec: &str| Method::parse(spec, 0.0).unwrap_err().to_string();
    assert!(err("semapp2/poisson+log-linear@also=stop").contains("unknown target"));
    assert!(err("semapp2/poisson@also=stops+stops").contains("twice"));
    assert!(err("class-prior@also=stops").contains("not a network"));

    let scenes: Vec<_> = [("a", 0), ("b", 3), ("c", 6)]
        .into_iter()
        .map(|(n, o)| stripes_with_stops(n, o))
        .collect();
    let refused = |spec: &str, scenes: &[semapp_core::dataset::Scene]| {
        let mut cfg = config();
        cfg.methods = vec![Method::parse(spec, 0.0).unwrap()];
        let tmp = tempfile::tempdir().unwrap();
        let e = run_crossval(&cfg, scenes, tmp.path(), Device::flex(), &Quiet).unwrap_err();
        // Refused before anything is written.
        assert!(!tmp.path().join("crossval.json").exists(), "{spec}");
        e.to_string()
    };
    let e = refused("semapp2/poisson+log-linear@also=occupancy", &scenes);
    assert!(e.contains("the target it is scored on"), "{e}");
    let e = refused("semapp2/poisson+log-linear@also=speed", &scenes);
    assert!(e.contains("does not model speed"), "{e}");
    let e = refused("semapp2/poisson+log-linear@also=stops@mix", &scenes);
    assert!(e.contains("without @also"), "{e}");
    let mut lacking = scenes.clone();
    lacking[1].stops = None;
    let e = refused("semapp2/poisson+log-linear@also=stops", &lacking);
    assert!(
        e.contains("map b") && e.contains("no stops ground truth"),
        "{e}"
    );
}

/// `@refit` trains again on the training and validation maps together, for
/// the epochs the shared first run chose on the validation maps, and
/// predicts with that second run; its test map's ground truth reaches
/// neither run. An epoch-0 choice (the prior) refits the prior alone.
#[test]
fn a_refit_network_trains_again_on_its_validation_maps_for_the_chosen_epochs() {
    use semapp_core::baselines::{NetworkPrior, PriorKind, PRIOR_FLOOR};
    use semapp_core::train::RunState;
    let _serial = RNG_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let plain = Method::parse("semapp2/poisson+log-linear", 0.0).unwrap();
    let refit = Method::parse("semapp2/poisson+log-linear@refit", 0.0).unwrap();
    assert_eq!(refit.label(), "semapp2-tiny-poisson-ll-refit");
    assert_eq!(refit.run_label(0), plain.run_label(0));
    let mut cfg = config();
    cfg.methods = vec![plain.clone(), refit.clone()];
    cfg.folds = vec!["a".into()];
    // By validation loss, which has no epoch-0 candidate: an epoch is chosen.
    cfg.selection = Selection::ValLoss;
    cfg.vit_recipe.warmup_epochs = 0.0;
    let scenes: Vec<_> = [("a", 0), ("b", 3), ("c", 6), ("d", 8)]
        .into_iter()
        .map(|(n, o)| stripes(n, o))
        .collect();
    let mut altered = scenes.clone();
    off_the_paths(altered[0].occupancy.as_mut().unwrap(), &scenes[0]);
    let tmp = tempfile::tempdir().unwrap();
    let (one, two) = (tmp.path().join("one"), tmp.path().join("two"));
    let report = run_crossval(&cfg, &scenes, &one, Device::flex(), &Quiet).unwrap();
    run_crossval(&cfg, &altered, &two, Device::flex(), &Quiet).unwrap();
    let got = read_prediction(&one, "a", &refit.label()).unwrap();
    assert_eq!(
        got.data(),
        read_prediction(&two, "a", &refit.label()).unwrap().data()
    );
    assert!((got.sum() - 1.0).abs() < 1e-4);

    let fold = one.join("folds/a");
    assert_eq!(
        run_dirs(&fold),
        ["semapp2-tiny-poisson-ll", "semapp2-tiny-poisson-ll-refit"]
    );
    let read = |dir: &str, file: &str| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(fold.join(dir).join(file)).unwrap()).unwrap()
    };
    let result = |m: &Method| {
        report
            .per_map
            .iter()
            .find(|r| r.method == m.label())
            .unwrap()
            .clone()
    };
    let (first, second) = (result(&plain), result(&refit));
    let mut all = first.train.clone();
    all.extend(first.val.iter().cloned());
    all.sort();
    assert_eq!(all, ["b", "c", "d"]);
    assert_eq!(second.train, all);
    assert_eq!(second.val, first.val);
    let chosen = first.best_epoch.unwrap();
    assert!(chosen >= 1);
    assert_eq!(second.best_epoch, Some(chosen));
    let config = read("semapp2-tiny-poisson-ll-refit", "config.json");
    assert_eq!(config["train_scenes"], serde_json::json!(all));
    assert_eq!(config["val_scenes"], serde_json::json!([]));
    assert_eq!(config["recipe"]["patience"], 0);
    assert_eq!(config["recipe"]["epochs"], cfg.vit_recipe.epochs);
    let state: RunState =
        serde_json::from_value(read("semapp2-tiny-poisson-ll-refit", "state.json")).unwrap();
    assert_eq!(state.epochs_done, chosen);
    let apart: f32 = got
        .data()
        .iter()
        .zip(read_prediction(&one, "a", &plain.label()).unwrap().data())
        .map(|(a, b)| (a - b).abs())
        .sum();
    assert!(apart > 1e-4, "the refit predicts what the first run does");

    // At learning rate 0 no epoch beats the prior on validation KL: the
    // refit trains no epoch and predicts the prior fitted on all three maps.
    cfg.selection = Selection::ValKl;
    cfg.vit_recipe.base_lr = 0.0;
    cfg.methods = vec![refit.clone()];
    let zero = tmp.path().join("zero");
    let report = run_crossval(&cfg, &scenes, &zero, Device::flex(), &Quiet).unwrap();
    assert_eq!(report.per_map[0].best_epoch, Some(0));
    let refs: Vec<_> = scenes[1..].iter().collect();
    let q = NetworkPrior::fit(
        PriorKind::LogLinear,
        &refs,
        Target::Occupancy,
        &cfg.loglinear,
    )
    .unwrap()
    .distribution(&scenes[0])
    .unwrap();
    let n = q.len() as f64;
    let got = read_prediction(&zero, "a", &refit.label()).unwrap();
    for (g, &want) in got.data().iter().zip(q.data()) {
        let want = (1.0 - PRIOR_FLOOR) * want as f64 + PRIOR_FLOOR / n;
        assert!(
            (*g as f64 - want).abs() < 1e-5 * want.max(1e-3),
            "{g} vs {want}"
        );
    }
}

#[test]
fn refits_that_cannot_be_say_why() {
    let err = |spec: &str| Method::parse(spec, 0.0).unwrap_err().to_string();
    assert!(err("semapp2/poisson+log-linear@refit@shrink").contains("one or the other"));
    assert!(err("log-linear@refit").contains("not a network"));
    let mut cfg = config();
    cfg.methods = vec![Method::parse("semapp2/poisson+log-linear@refit", 0.0).unwrap()];
    cfg.val_count = 0;
    let scenes = vec![stripes("a", 0), stripes("b", 3), stripes("c", 6)];
    let tmp = tempfile::tempdir().unwrap();
    let e = run_crossval(&cfg, &scenes, tmp.path(), Device::flex(), &Quiet)
        .unwrap_err()
        .to_string();
    assert!(e.contains("--val 0"), "{e}");
    assert!(!tmp.path().join("crossval.json").exists());
}
