//! End-to-end runs of the `semapp` binary on the built-in example and on bad input.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn semapp(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_semapp"))
        .args(args)
        .output()
        .expect("run semapp")
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn example_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../examples/tiny")
}

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

/// A training run small enough for a test: one epoch of two 32-cell windows per map.
const SMALL_TRAINING: [&str; 10] = [
    "--epochs",
    "1",
    "--crops-per-scene",
    "2",
    "--crop-size",
    "32",
    "--patch",
    "8",
    "--val-crops",
    "1",
];

/// The example map imported twice, as scenes "left" and "right" of `ds`.
fn import_left_and_right(ds: &Path) {
    let ex = example_dir();
    for name in ["left", "right"] {
        let o = semapp(&[
            "import",
            "map",
            "--map",
            s(&ex.join("tiny_colors.png")),
            "--classes",
            "sdd13",
            "--shades",
            s(&ex.join("tiny_shades.png")),
            "--metres-per-pixel",
            "0.1",
            "--tracks",
            s(&ex.join("tracks.csv")),
            "--name",
            name,
            "--out",
            s(ds),
        ]);
        assert!(o.status.success(), "{}", text(&o));
    }
}

#[test]
fn example_runs_end_to_end() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("ex");
    let o = semapp(&["example", "--out", s(&out)]);
    assert!(o.status.success(), "{}", text(&o));
    let t = text(&o);
    assert!(t.contains("40 tracks"), "{t}");
    assert!(t.contains("spatial EMD"), "{t}");
    let scene = out.join("dataset/tiny-courtyard");
    for f in [
        "scene.toml",
        "semantics.npy",
        "occupancy.npy",
        "stops.npy",
        "speed.npy",
    ] {
        assert!(scene.join(f).is_file(), "{f} missing");
    }
    assert!(out.join("render/tiny-courtyard_semantics.png").is_file());
    assert!(out.join("crops/tiny-courtyard_inputs.npy").is_file());

    // inspect: table and JSON agree with the scene.
    let o = semapp(&["inspect", s(&out.join("dataset")), "--json"]);
    assert!(o.status.success(), "{}", text(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v[0]["name"], "tiny-courtyard");
    assert_eq!(v[0]["width"], 100);
    assert_eq!(v[0]["height"], 75);
    assert_eq!(v[0]["track_count"], 40);
    let fractions = v[0]["class_fractions"].as_object().unwrap();
    let exclusive: f64 = fractions
        .iter()
        .filter(|(k, _)| k.as_str() != "shaded area")
        .map(|(_, v)| v.as_f64().unwrap())
        .sum();
    assert!((exclusive - 1.0).abs() < 1e-4, "{exclusive}");

    // score: a prediction equal to the ground truth scores 0 everywhere.
    let o = semapp(&[
        "score",
        s(&out.join("dataset")),
        "--scene",
        "tiny-courtyard",
        "--prediction",
        s(&scene.join("occupancy.npy")),
        "--json",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(v["kl"].as_f64().unwrap().abs() < 1e-9);
    assert!(v["spatial_emd_m"].as_f64().unwrap().abs() < 1e-9);
}

#[test]
fn import_map_with_tracks_then_crops() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = tmp.path().join("ds");
    let ex = example_dir();
    let o = semapp(&[
        "import",
        "map",
        "--map",
        s(&ex.join("tiny_colors.png")),
        "--classes",
        s(&ex.join("labelmap.txt")),
        "--shades",
        s(&ex.join("tiny_shades.png")),
        "--metres-per-pixel",
        "0.1",
        "--tracks",
        s(&ex.join("tracks.csv")),
        "--name",
        "courtyard",
        "--out",
        s(&ds),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let o = semapp(&[
        "crops",
        s(&ds),
        "--size",
        "32",
        "--per-scene",
        "10",
        "--symmetries",
        "all",
        "--out",
        s(&tmp.path().join("crops")),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("80 crops in all"), "{}", text(&o));
}

#[test]
fn bad_input_fails_clearly_and_leaves_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let ex = example_dir();
    // A track CSV with a bad number on line 3.
    let bad = tmp.path().join("bad.csv");
    std::fs::write(&bad, "track_id,t_s,x_m,y_m\n1,0,1,1\n1,0.2,abc,1\n").unwrap();
    let ds = tmp.path().join("ds");
    let o = semapp(&[
        "import",
        "map",
        "--map",
        s(&ex.join("tiny_colors.png")),
        "--metres-per-pixel",
        "0.1",
        "--tracks",
        s(&bad),
        "--name",
        "x",
        "--out",
        s(&ds),
    ]);
    assert!(!o.status.success());
    let t = text(&o);
    assert!(t.contains("bad.csv:3: x_m \"abc\" is not a number"), "{t}");
    // The dataset directory holds no scene and no staging leftovers.
    let left: Vec<_> = std::fs::read_dir(&ds)
        .map(|d| d.map(|e| e.unwrap().file_name()).collect())
        .unwrap_or_default();
    assert!(left.is_empty(), "{left:?}");

    // A map pixel that is no legend colour names the file and pixel.
    let img = image::RgbImage::from_pixel(20, 10, image::Rgb([0, 0, 255]));
    let png = tmp.path().join("blue.png");
    img.save(&png).unwrap();
    let o = semapp(&[
        "import",
        "map",
        "--map",
        s(&png),
        "--metres-per-pixel",
        "0.1",
        "--name",
        "x",
        "--out",
        s(&ds),
    ]);
    assert!(!o.status.success());
    assert!(
        text(&o).contains("blue.png: pixel (x=0, y=0) has colour (0,0,255)"),
        "{}",
        text(&o)
    );

    // Unknown class set and unknown target are explained.
    let o = semapp(&[
        "import",
        "map",
        "--map",
        s(&png),
        "--classes",
        "sdd7",
        "--metres-per-pixel",
        "0.1",
        "--name",
        "x",
        "--out",
        s(&ds),
    ]);
    assert!(text(&o).contains("use sdd13, sdd9, ynet5"), "{}", text(&o));
    let o = semapp(&["crops", s(&ds), "--target", "speedy"]);
    assert!(text(&o).contains("unknown target"), "{}", text(&o));
}

#[test]
fn train_predict_and_crossval_on_the_example_map() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = tmp.path().join("ds");
    import_left_and_right(&ds);
    let small = SMALL_TRAINING;
    let run = tmp.path().join("run");
    let mut args = vec![
        "train",
        "--data",
        s(&ds),
        "--model",
        "semapp2",
        "--objective",
        "paper",
        "--test",
        "left",
        "--val",
        "0",
        "--out",
        s(&run),
    ];
    args.extend(small);
    let o = semapp(&args);
    assert!(o.status.success(), "{}", text(&o));
    assert!(run.join("best.bpk").is_file() && run.join("metrics.csv").is_file());
    let pred = tmp.path().join("pred");
    let o = semapp(&[
        "predict",
        "--run",
        s(&run),
        "--data",
        s(&ds),
        "--scene",
        "left",
        "--out",
        s(&pred),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("spatial EMD"), "{}", text(&o));
    assert!(pred.join("left_occupancy.npy").is_file());
    // The run through a safetensors file and back predicts the same map,
    // with test-time symmetries too.
    let st = tmp.path().join("run.safetensors");
    let back = tmp.path().join("run-back");
    let o = semapp(&["weights", "export", "--run", s(&run), "--out", s(&st)]);
    assert!(o.status.success(), "{}", text(&o));
    let o = semapp(&["weights", "import", s(&st), "--out", s(&back)]);
    assert!(o.status.success(), "{}", text(&o));
    let o = semapp(&["weights", "import", s(&st), "--out", s(&back)]);
    assert!(!o.status.success() && text(&o).contains("already holds a run"));
    for (dir, out) in [(&run, "pred-tta"), (&back, "pred-back")] {
        let o = semapp(&[
            "predict",
            "--run",
            s(dir),
            "--data",
            s(&ds),
            "--scene",
            "left",
            "--tta",
            "--out",
            s(&tmp.path().join(out)),
        ]);
        assert!(o.status.success(), "{}", text(&o));
    }
    let read = |out: &str| std::fs::read(tmp.path().join(out).join("left_occupancy.npy")).unwrap();
    assert_eq!(read("pred-tta"), read("pred-back"));
    // In strips streamed to disk: the same map, without pictures or scores.
    let o = semapp(&[
        "predict",
        "--run",
        s(&run),
        "--data",
        s(&ds),
        "--scene",
        "left",
        "--tta",
        "--tiled",
        "--strip-rows",
        "20",
        "--out",
        s(&tmp.path().join("pred-tiled")),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("in strips of"), "{}", text(&o));
    let values = |out: &str| {
        let (_, v) =
            semapp_core::dataset::read_npy(&tmp.path().join(out).join("left_occupancy.npy"))
                .unwrap();
        v
    };
    let (tiled, whole) = (values("pred-tiled"), values("pred-tta"));
    let peak = whole.iter().copied().fold(0f32, f32::max);
    assert!(tiled
        .iter()
        .zip(&whole)
        .all(|(a, b)| (a - b).abs() <= 1e-5 * peak));
    assert!(!tmp.path().join("pred-tiled/left_occupancy.png").exists());
    // A prior with route features predicts whole maps; in tiles it is
    // refused before anything is written.
    let routes = tmp.path().join("run-routes");
    let mut args = vec![
        "train",
        "--data",
        s(&ds),
        "--objective",
        "poisson+log-linear",
        "--routes",
        "--test",
        "left",
        "--val",
        "0",
        "--out",
        s(&routes),
    ];
    args.extend(small);
    let o = semapp(&args);
    assert!(o.status.success(), "{}", text(&o));
    for (tiled, out) in [(false, "pred-routes"), (true, "pred-routes-tiled")] {
        let out = tmp.path().join(out);
        let mut args = vec!["predict", "--run", s(&routes), "--data", s(&ds)];
        args.extend(["--scene", "left", "--out", s(&out)]);
        if tiled {
            args.push("--tiled");
        }
        let o = semapp(&args);
        assert_eq!(o.status.success(), !tiled, "{}", text(&o));
        if tiled {
            assert!(text(&o).contains("route features"), "{}", text(&o));
            assert!(!out.exists(), "a refused prediction left its directory");
        } else {
            assert!(out.join("left_occupancy.npy").is_file());
        }
    }
    // A run that corrects a prior and has a validation map chooses the
    // weight on its correction there; `predict --correction-weight auto`
    // uses it, and a run without one says why it cannot. The defaults are
    // that recipe: a Poisson correction to the log-linear model, its best
    // epoch by validation KL.
    let shrunk = tmp.path().join("run-shrink");
    let mut args = vec![
        "train",
        "--data",
        s(&ds),
        "--train-scenes",
        "left",
        "--val-scenes",
        "right",
        "--out",
        s(&shrunk),
    ];
    args.extend(small);
    let o = semapp(&args);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("lowest validation KL"), "{}", text(&o));
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(shrunk.join("config.json")).unwrap())
            .unwrap();
    assert_eq!(config["objective"]["type"], "poisson", "{config}");
    assert_eq!(config["objective"]["prior"], "log-linear", "{config}");
    assert_eq!(config["selection"], "val_kl", "{config}");
    let choice: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(shrunk.join("correction.json")).unwrap())
            .unwrap();
    assert!(choice["weight"].as_f64().is_some(), "{choice}");
    let predict_left = |run: &Path, flag: &str, value: &str, out: &Path| {
        semapp(&[
            "predict",
            "--run",
            s(run),
            "--data",
            s(&ds),
            "--scene",
            "left",
            flag,
            value,
            "--out",
            s(out),
        ])
    };
    let auto = tmp.path().join("pred-auto");
    let o = predict_left(&shrunk, "--correction-weight", "auto", &auto);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        text(&o).contains("chosen on the run's validation maps"),
        "{}",
        text(&o)
    );
    // A prior mix on the same run predicts a distribution.
    let mixed = tmp.path().join("pred-mix");
    let o = predict_left(&shrunk, "--prior-mix", "0.3", &mixed);
    assert!(o.status.success(), "{}", text(&o));
    assert!(mixed.is_dir());
    for (flag, weight, says) in [
        ("--correction-weight", "auto", "correction.json"),
        ("--correction-weight", "0.5", "corrects a prior"),
        ("--correction-weight", "half", "neither a number nor auto"),
        ("--prior-mix", "0.3", "corrects a prior"),
        ("--prior-mix", "1.5", "not a share between 0"),
    ] {
        let out = tmp.path().join("pred-refused");
        let o = predict_left(&run, flag, weight, &out);
        assert!(
            !o.status.success() && text(&o).contains(says),
            "{flag} {weight}: {}",
            text(&o)
        );
        assert!(
            !out.exists(),
            "{flag} {weight}: a refused prediction left its directory"
        );
    }
    // A cross-fitted prior needs a second training map to fit each one's on.
    let mut args = vec![
        "train",
        "--data",
        s(&ds),
        "--objective",
        "poisson+log-linear",
        "--cross-fit-prior",
        "map",
        "--train-scenes",
        "left",
        "--val-scenes",
        "right",
        "--out",
    ];
    let lone = tmp.path().join("run-xfit");
    args.push(s(&lone));
    args.extend(small);
    let o = semapp(&args);
    assert!(
        !o.status.success() && text(&o).contains("leaves no training map"),
        "{}",
        text(&o)
    );
    assert!(!lone.exists(), "a refused run left its directory");
    let o = semapp(&["weights", "export", "--run", s(&ds), "--out", s(&st)]);
    assert!(
        !o.status.success() && text(&o).contains("config.json"),
        "{}",
        text(&o)
    );
    let cv = tmp.path().join("cv");
    let mut args = vec![
        "eval",
        "crossval",
        "--data",
        s(&ds),
        "--models",
        "semapp2,uniform,class-prior",
        "--val",
        "0",
        "--out",
        s(&cv),
    ];
    args.extend(small);
    let o = semapp(&args);
    assert!(o.status.success(), "{}", text(&o));
    let md = std::fs::read_to_string(cv.join("report.md")).unwrap();
    assert!(
        md.contains("| uniform | 2 |") && md.contains("| semapp2-tiny | 2 |"),
        "{md}"
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(cv.join("report.json")).unwrap()).unwrap();
    assert_eq!(v["per_map"].as_array().unwrap().len(), 6);
    // An ablation: one cross-validation per patch size, one table.
    let ab = tmp.path().join("ab");
    let mut args = vec![
        "eval",
        "ablation",
        "--data",
        s(&ds),
        "--models",
        "semapp2,uniform",
        "--val",
        "0",
        "--out",
        s(&ab),
        "--vary",
        "patch",
        "--values",
        "8,16",
    ];
    args.extend([
        "--epochs",
        "1",
        "--crops-per-scene",
        "2",
        "--crop-size",
        "32",
        "--val-crops",
        "1",
    ]);
    let o = semapp(&args);
    assert!(o.status.success(), "{}", text(&o));
    let table = std::fs::read_to_string(ab.join("ablation.md")).unwrap();
    assert!(
        table.contains("| 8 | semapp2-tiny | 2 |") && table.contains("| 16 | uniform | 2 |"),
        "{table}"
    );
}

#[test]
fn sim_writes_importable_scenes_and_rejects_bad_settings() {
    let tmp = tempfile::tempdir().unwrap();
    let sim = tmp.path().join("sim");
    let data = tmp.path().join("data");
    let o = semapp(&[
        "sim",
        "--out",
        s(&sim),
        "--scenes",
        "2",
        "--size",
        "30",
        "--duration",
        "60",
        "--seed",
        "4",
        "--import",
        s(&data),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    for scene in ["city-000", "city-001"] {
        for f in [
            "map.png",
            "map_shades.png",
            "labelmap.txt",
            "annotations.txt",
        ] {
            assert!(sim.join(scene).join(f).is_file(), "{scene}/{f} missing");
        }
        assert!(data.join(scene).join("occupancy.npy").is_file());
    }
    // The same folder imports again through `import sim`, and a single scene
    // through the generic map importer with the scale from estimated_scales.yaml.
    let o = semapp(&["import", "sim", s(&sim), "--out", s(&tmp.path().join("d2"))]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        text(&o).contains("2 scene(s) (2 with ground truth)"),
        "{}",
        text(&o)
    );
    // Importing again into the same dataset refuses, names the scenes and
    // writes nothing; --overwrite replaces them.
    let d2 = tmp.path().join("d2");
    let before = std::fs::metadata(d2.join("city-000/scene.toml"))
        .unwrap()
        .modified()
        .unwrap();
    let o = semapp(&["import", "sim", s(&sim), "--out", s(&d2)]);
    assert!(!o.status.success());
    assert!(
        text(&o).contains("already holds scene(s) city-000, city-001"),
        "{}",
        text(&o)
    );
    assert_eq!(
        std::fs::read_dir(&d2).unwrap().count(),
        2,
        "staging left behind"
    );
    let after = std::fs::metadata(d2.join("city-000/scene.toml"))
        .unwrap()
        .modified()
        .unwrap();
    assert_eq!(before, after);
    let o = semapp(&["import", "sim", s(&sim), "--out", s(&d2), "--overwrite"]);
    assert!(o.status.success(), "{}", text(&o));
    let scales = std::fs::read_to_string(sim.join("estimated_scales.yaml")).unwrap();
    assert!(scales.contains("city-001:\n  video0:\n"), "{scales}");
    let o = semapp(&[
        "import",
        "map",
        "--map",
        s(&sim.join("city-001/map.png")),
        "--classes",
        s(&sim.join("city-001/labelmap.txt")),
        "--metres-per-pixel",
        "0.1",
        "--shades",
        s(&sim.join("city-001/map_shades.png")),
        "--sdd-annotations",
        s(&sim.join("city-001/annotations.txt")),
        "--sdd-metres-per-pixel",
        "0.025",
        "--name",
        "one",
        "--out",
        s(&tmp.path().join("d3")),
    ]);
    assert!(o.status.success(), "{}", text(&o));

    for (args, needle) in [
        (
            vec!["--destinations", "border=1,cafe=2"],
            "unknown place \"cafe\"",
        ),
        (vec!["--origins", "sitting=1"], "not origins"),
        (vec!["--size", "5"], "at least 20 m"),
        (vec!["--rate=-1"], "arrival rate"),
        (
            vec!["--size", "2000", "--rate", "0.5", "--map-resolution", "0.4"],
            "at most 1 km²",
        ),
        (vec!["--size", "2000", "--rate", "0"], "million map pixels"),
    ] {
        let out = tmp.path().join("bad");
        let mut a = vec!["sim", "--out", s(&out), "--scenes", "1"];
        a.extend(args);
        let o = semapp(&a);
        assert!(!o.status.success());
        assert!(text(&o).contains(needle), "{needle}: {}", text(&o));
        assert!(!out.exists(), "partial output left behind");
    }
    // The map alone, city-sized at one pixel per cell: no tracks, no ground truth.
    let city = tmp.path().join("city");
    let city_data = tmp.path().join("city-data");
    let o = semapp(&[
        "sim",
        "--out",
        s(&city),
        "--scenes",
        "1",
        "--size",
        "40",
        "--rate",
        "0",
        "--map-resolution",
        "0.4",
        "--import",
        s(&city_data),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(city_data.join("city-000/semantics.npy").is_file());
    assert!(!city_data.join("city-000/occupancy.npy").exists());
    // A folder that is not a simulation is never replaced.
    let o = semapp(&["sim", "--out", s(&data), "--scenes", "1", "--size", "20"]);
    assert!(!o.status.success());
    assert!(text(&o).contains("not a simulation folder"), "{}", text(&o));
    assert!(data.join("city-000/occupancy.npy").is_file());
}

/// Out-of-range settings are refused by the argument parser, naming the
/// flag, before any data is read or any run directory is made.
/// A speed network: the MAE objective correcting the class prior's speed
/// trains on one map, validates on the other and predicts speeds (m/s,
/// never negative); whole-map only, and only for speed.
#[test]
fn speed_network_corrects_the_class_prior_speed() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = tmp.path().join("ds");
    import_left_and_right(&ds);
    let train = |objective: &str, target: &str, out: &Path| {
        semapp(
            &[
                "train",
                "--data",
                s(&ds),
                "--target",
                target,
                "--objective",
                objective,
                "--train-scenes",
                "left",
                "--val-scenes",
                "right",
                "--out",
                s(out),
            ]
            .into_iter()
            .chain(SMALL_TRAINING)
            .collect::<Vec<_>>(),
        )
    };
    let run = tmp.path().join("run-speed");
    let o = train("mae+class-prior", "speed", &run);
    assert!(o.status.success(), "{}", text(&o));
    assert!(run.join("prior.json").is_file());
    let predict = |extra: &[&str], out: &Path| {
        let mut args = vec![
            "predict",
            "--run",
            s(&run),
            "--data",
            s(&ds),
            "--scene",
            "left",
            "--out",
            s(out),
        ];
        args.extend(extra);
        semapp(&args)
    };
    let pred = tmp.path().join("pred-speed");
    let o = predict(&[], &pred);
    assert!(o.status.success(), "{}", text(&o));
    let (_, v) = semapp_core::dataset::read_npy(&pred.join("left_speed.npy")).unwrap();
    assert!(v.iter().all(|&x| x >= 0.0) && v.iter().any(|&x| x > 0.0));
    let tiled = tmp.path().join("pred-speed-tiled");
    let o = predict(&["--tiled"], &tiled);
    assert!(
        !o.status.success() && text(&o).contains("whole-map"),
        "{}",
        text(&o)
    );
    assert!(!tiled.exists(), "a refused prediction left its directory");
    let wrong = tmp.path().join("run-wrong");
    for (objective, target, says) in [
        ("mae", "occupancy", "models speed, not occupancy"),
        ("poisson+class-prior", "speed", "not speed"),
    ] {
        let o = train(objective, target, &wrong);
        assert!(
            !o.status.success() && text(&o).contains(says),
            "{objective} on {target}: {}",
            text(&o)
        );
        assert!(!wrong.exists(), "{objective} on {target} left a run");
    }
}

#[test]
fn bad_training_settings_are_refused_before_any_work() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let data = tmp.path().join("no-such-dataset");
    for (flag, value, needle) in [
        ("--batch", "0", "at least 1"),
        ("--epochs", "0", "at least 1"),
        ("--patch", "7", "use 4, 8, 16 or 32"),
        ("--crop-size", "4", "at least 8"),
        ("--mask-ratio", "1", "[0, 1)"),
        ("--lr", "0", "positive"),
        ("--target-scale", "mean", "possible values"),
        ("--select-by", "val", "possible values"),
        ("--device", "gpu", "possible values"),
        ("--threads", "0", "not in 1.."),
        ("--symmetries", "id,rot45", "rot45"),
        ("--model", "transformer", "possible values"),
        ("--preset", "medium", "possible values"),
        ("--target", "occupancy,crowds", "unknown target \"crowds\""),
    ] {
        let o = semapp(&["train", "--data", s(&data), "--out", s(&out), flag, value]);
        assert!(!o.status.success(), "{flag} {value} was accepted");
        let t = text(&o);
        assert!(
            t.contains(flag) && t.contains(needle),
            "{flag} {value}: {t}"
        );
        assert!(!out.exists(), "{flag} {value}: a run directory was made");
    }
    // Settings that contradict each other are refused before the dataset is
    // read (the missing dataset would otherwise be the error): a preset of
    // the other family, route features without the log-linear prior, and
    // distributions with speed, whose default objectives differ, in one
    // network without the paper's objective.
    for (extra, says) in [
        (
            &["--model", "semapp", "--preset", "tiny"][..],
            "--preset tiny is a ViT preset",
        ),
        (
            &["--objective", "poisson+class-prior", "--routes"][..],
            "--objective poisson+log-linear",
        ),
        (
            &["--target", "occupancy,speed"][..],
            "occupancy and speed are trained with different objectives",
        ),
    ] {
        let mut args = vec!["train", "--data", s(&data), "--out", s(&out)];
        args.extend(extra);
        let o = semapp(&args);
        assert!(
            !o.status.success() && text(&o).contains(says),
            "{extra:?}: {}",
            text(&o)
        );
        assert!(!out.exists(), "{extra:?}: a run directory was made");
    }
    // --device and --threads are global: before or after the subcommand.
    let o = semapp(&[
        "--device",
        "gpu",
        "train",
        "--data",
        s(&data),
        "--out",
        s(&out),
    ]);
    assert!(!o.status.success() && text(&o).contains("possible values"));
}

#[test]
fn export_refuses_bad_input_before_writing_anything() {
    let tmp = tempfile::tempdir().unwrap();
    let ex = tmp.path().join("ex");
    assert!(semapp(&["example", "--out", s(&ex)]).status.success());
    let data = ex.join("dataset");
    let out = tmp.path().join("ros");
    let missing = tmp.path().join("nowhere.npy");
    let bad_grid = tmp.path().join("cube.npy");
    semapp_core::dataset::write_npy(&bad_grid, &[2, 2, 2], &[0.0; 8]).unwrap();
    let nan_grid = tmp.path().join("nan.npy");
    semapp_core::dataset::write_npy(&nan_grid, &[1, 2], &[0.5, f32::NAN]).unwrap();
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            vec!["--grid", s(&missing), "--resolution", "0.4"],
            "nowhere.npy",
        ),
        (
            vec!["--grid", s(&bad_grid), "--resolution", "0.4"],
            "[2, 2, 2]",
        ),
        (
            vec!["--grid", s(&nan_grid), "--resolution", "0.4"],
            "col 1, row 0",
        ),
        (vec!["--grid", s(&nan_grid)], "--resolution"),
        (vec!["--grid", s(&nan_grid), "--resolution", "-1"], "-1"),
        (
            vec![
                "--data",
                s(&data),
                "--scene",
                "tiny-courtyard",
                "--origin",
                "1,2",
            ],
            "x,y,yaw",
        ),
        (
            vec![
                "--data",
                s(&data),
                "--scene",
                "tiny-courtyard",
                "--max-value",
                "101",
            ],
            "101",
        ),
        (
            vec![
                "--data",
                s(&data),
                "--scene",
                "tiny-courtyard",
                "--quantile",
                "0",
            ],
            "quantile",
        ),
        (vec!["--data", s(&data), "--scene", "nowhere"], "nowhere"),
    ];
    for (args, says) in cases {
        let mut all = vec!["export", "--format", "map-server", "--out", s(&out)];
        all.extend(args.iter());
        let o = semapp(&all);
        let t = text(&o);
        assert!(!o.status.success(), "{all:?} succeeded: {t}");
        assert!(t.contains(says), "{all:?}: {t}");
        assert!(!out.exists(), "{all:?} left {}", out.display());
    }
    // The same scene exports, and says what it wrote.
    let o = semapp(&[
        "export",
        "--format",
        "rosbag",
        "--data",
        s(&data),
        "--scene",
        "tiny-courtyard",
        "--targets",
        "occupancy,speed",
        "--out",
        s(&out),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        text(&o).contains("/semapp/tiny_courtyard_speed"),
        "{}",
        text(&o)
    );
    assert!(out.join("tiny_courtyard.bag").is_file());
}

#[test]
fn crossval_folds_as_concurrent_array_tasks_merge_like_one_run() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = tmp.path().join("ds");
    import_left_and_right(&ds);
    let args = |out: &Path| {
        vec![
            "eval".to_string(),
            "crossval".into(),
            "--data".into(),
            s(&ds).into(),
            "--models".into(),
            "uniform,class-prior,log-linear".into(),
            "--val".into(),
            "0".into(),
            "--out".into(),
            s(out).into(),
        ]
    };
    let seq = tmp.path().join("seq");
    let o = semapp(&args(&seq).iter().map(String::as_str).collect::<Vec<_>>());
    assert!(o.status.success(), "{}", text(&o));
    // Two array tasks at once, told their fold by Slurm's variable.
    let par = tmp.path().join("par");
    let tasks: Vec<_> = ["0", "1"]
        .iter()
        .map(|i| {
            Command::new(env!("CARGO_BIN_EXE_semapp"))
                .args(args(&par))
                .env("SLURM_ARRAY_TASK_ID", i)
                .stdout(std::process::Stdio::null())
                .spawn()
                .unwrap()
        })
        .collect();
    for mut t in tasks {
        assert!(t.wait().unwrap().success());
    }
    assert!(!par.join("report.json").exists(), "a task wrote the report");
    let o = semapp(&["eval", "report", s(&par)]);
    assert!(o.status.success(), "{}", text(&o));
    let per_map = |dir: &Path| {
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).unwrap())
                .unwrap();
        v["per_map"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| (r["test"].clone(), r["method"].clone(), r["metrics"].clone()))
            .collect::<Vec<_>>()
    };
    assert_eq!(per_map(&seq), per_map(&par));
    assert_eq!(per_map(&par).len(), 6);
    let mut bad = args(&par);
    bad.extend(["--fold-index".into(), "2".into()]);
    let o = semapp(&bad.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(
        !o.status.success() && text(&o).contains("folds 0..1"),
        "{}",
        text(&o)
    );
    let o = semapp(&["eval", "report", s(&ds)]);
    assert!(
        !o.status.success() && text(&o).contains("crossval.json"),
        "{}",
        text(&o)
    );
}
