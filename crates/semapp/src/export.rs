//! `semapp export`: grids as nav2 maps, nav2 costmap-filter masks or a ROS 1 bag.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};

use semapp_core::dataset::{read_npy, Scene, Target};
use semapp_core::export::nav2::{write_filter, write_map, Filter, MapMode, Nav2Files};
use semapp_core::export::rosbag::{write_bag, Stamp};
use semapp_core::export::{CellValues, Placement};
use semapp_core::grid::Grid;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Format {
    /// nav2 map_server map (PNG + YAML): value = max-value x prior / reference.
    MapServer,
    /// nav2 speed filter (type 2, m/s) from a speed grid: mask + parameters.
    SpeedFilter,
    /// nav2 keepout filter as preferred lanes: low cost where people walk.
    LanesFilter,
    /// ROS 1 bag with one latched nav_msgs/OccupancyGrid per grid on /semapp/<name>.
    Rosbag,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ModeArg {
    /// Grey level = value (exact).
    Raw,
    /// White = free, darker = busier (exact too, and readable by eye).
    Scale,
}

#[derive(Args)]
#[command(
    after_help = "The grid's top row is the map's highest y; --origin is the pose of its \
    lower-left corner.\n\
    Values: a prior g becomes round(max-value x min(1, g / reference)) with the reference the \
    --quantile of its positive cells; nav2's StaticLayer (trinary_costmap: false) turns a value v \
    into the cost floor(254 v / 100), a costmap filter into round(254 v / 100). --max-value 98 \
    keeps every cell of a prior below nav2's inscribed (99) and lethal (100) values.\n\
    Speed filter: value = clamp(round(speed / --speed-step), 1, 100) where people passed, 0 (no \
    limit) elsewhere; the filter's limit is --speed-step x value m/s.\n\n\
    Examples:\n  \
    semapp export --format map-server --data data/sdd13 --scene stanford_coupa3 --out ros/\n  \
    semapp export --format speed-filter --data data/sdd13 --scene stanford_coupa3 --targets speed --out ros/\n  \
    semapp export --format rosbag --grid pred/stanford_coupa3_occupancy.npy --resolution 0.4 --out ros/"
)]
pub struct ExportArgs {
    /// What to write.
    #[arg(long, value_enum)]
    pub format: Format,
    /// A grid to export (.npy, [H, W], e.g. from `semapp predict`); repeat for several
    /// grids in one bag.
    #[arg(long, conflicts_with_all = ["data", "scene"], requires = "resolution")]
    pub grid: Vec<PathBuf>,
    /// Or a scene's ground truth: the dataset directory ...
    #[arg(long, requires = "scene")]
    pub data: Option<PathBuf>,
    /// ... and the scene.
    #[arg(long, requires = "data")]
    pub scene: Option<String>,
    /// The scene's grids to export (comma-separated: occupancy, dwell, stops, speed).
    #[arg(long, value_delimiter = ',', default_value = "occupancy")]
    pub targets: Vec<Target>,
    /// Metres per cell (the scene's own with --data).
    #[arg(long, value_parser = crate::train::positive)]
    pub resolution: Option<f64>,
    /// Pose x,y,yaw (metres, radians) of the grid's lower-left corner in the map frame.
    #[arg(long, value_parser = parse_origin, default_value = "0,0,0")]
    pub origin: Origin,
    /// How map-server images encode values.
    #[arg(long, value_enum, default_value_t = ModeArg::Scale)]
    pub mode: ModeArg,
    /// Value of the busiest cells (1..=100).
    #[arg(long, default_value_t = 98, value_parser = clap::value_parser!(u8).range(1..=100))]
    pub max_value: u8,
    /// Quantile of the positive cells that gets --max-value (1: the maximum).
    #[arg(long, default_value_t = 1.0, value_parser = unit_quantile)]
    pub quantile: f64,
    /// Speed filter: metres per second per mask value (100 values: up to 100 x step).
    #[arg(long, default_value_t = 0.02, value_parser = crate::train::positive)]
    pub speed_step: f64,
    /// Frame of the bag's messages.
    #[arg(long, default_value = "map")]
    pub frame_id: String,
    /// Output directory (created if needed).
    #[arg(long)]
    pub out: PathBuf,
    /// Base name of the files (default: <scene>_<target>, or the grid file's name;
    /// a bag: the scene's name); with several grids, each grid's own name follows it.
    #[arg(long)]
    pub name: Option<String>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Origin(pub [f64; 3]);

fn parse_origin(s: &str) -> std::result::Result<Origin, String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let [x, y, yaw] = parts[..] else {
        return Err(format!("{s:?}: give x,y,yaw (three numbers)"));
    };
    let num = |v: &str| {
        v.parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| format!("{v:?} is not a finite number"))
    };
    Ok(Origin([num(x)?, num(y)?, num(yaw)?]))
}

fn unit_quantile(s: &str) -> std::result::Result<f64, String> {
    match s.parse::<f64>() {
        Ok(q) if q > 0.0 && q <= 1.0 => Ok(q),
        _ => Err(format!("{s:?}: a quantile in (0, 1]")),
    }
}

/// A ROS name: a letter, then letters, digits and '_' (anything else becomes '_').
fn ros_name(s: &str) -> String {
    let mut n: String = s
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
        .collect();
    if !n.starts_with(|c: char| c.is_ascii_alphabetic()) {
        n.insert(0, 'g');
    }
    n
}

pub fn run(args: ExportArgs) -> Result<()> {
    // Every grid is read and converted before anything is written.
    let (grids, resolution): (Vec<(String, Grid)>, f64) = match (&args.data, &args.scene) {
        (Some(data), Some(scene)) => {
            let s =
                Scene::read(&data.join(scene)).with_context(|| format!("reading scene {scene}"))?;
            let mut grids = Vec::new();
            for &t in &args.targets {
                let g = s.target(t).with_context(|| {
                    format!("scene {scene} has no {t} ground truth (see `semapp inspect`)")
                })?;
                grids.push((ros_name(&format!("{scene}_{t}")), g.clone()));
            }
            (grids, args.resolution.unwrap_or(s.meta.cell_m))
        }
        _ if !args.grid.is_empty() => {
            let mut grids = Vec::new();
            for path in &args.grid {
                let (shape, data) = read_npy(path)?;
                let [h, w] = shape[..] else {
                    bail!(
                        "{}: a grid is [H, W], this array is {shape:?}",
                        path.display()
                    );
                };
                let g = Grid::from_vec(w, h, data).with_context(|| {
                    format!("{}: size does not match its shape", path.display())
                })?;
                let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned());
                grids.push((ros_name(&stem.unwrap_or_else(|| "grid".into())), g));
            }
            let r = args
                .resolution
                .context("--resolution (metres per cell) is needed with --grid")?;
            (grids, r)
        }
        _ => bail!("give --grid FILE.npy --resolution M, or --data DIR --scene NAME"),
    };
    let placement = Placement::new(resolution, args.origin.0)?;
    let named = |own: &str| match (&args.name, grids.len()) {
        (Some(n), 1) => ros_name(n),
        (Some(n), _) => ros_name(&format!("{n}_{own}")),
        _ => own.to_owned(),
    };
    let mut values = Vec::new();
    for (own, g) in &grids {
        let v = match args.format {
            Format::SpeedFilter => CellValues::speed_limits(g, args.speed_step),
            Format::LanesFilter => CellValues::preferred_lanes(g, args.max_value, args.quantile),
            Format::MapServer | Format::Rosbag => {
                CellValues::graded(g, args.max_value, args.quantile)
            }
        }
        .with_context(|| format!("converting {own}"))?;
        values.push((named(own), v));
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let show = |f: &Nav2Files| {
        let mut s = format!("{} + {}", f.image.display(), f.yaml.display());
        if let Some(p) = &f.params {
            s.push_str(&format!(" + {}", p.display()));
        }
        s
    };
    match args.format {
        Format::MapServer => {
            let mode = match args.mode {
                ModeArg::Raw => MapMode::Raw,
                ModeArg::Scale => MapMode::Scale,
            };
            for (name, v) in &values {
                println!(
                    "{}",
                    show(&write_map(v, &placement, mode, &args.out, name)?)
                );
            }
        }
        Format::SpeedFilter | Format::LanesFilter => {
            let filter = if args.format == Format::SpeedFilter {
                Filter::SpeedLimit {
                    multiplier: args.speed_step,
                }
            } else {
                Filter::Lanes
            };
            for (name, v) in &values {
                println!(
                    "{}",
                    show(&write_filter(v, &placement, filter, &args.out, name)?)
                );
            }
        }
        Format::Rosbag => {
            let base = match (&args.name, &args.scene, values.len()) {
                (Some(n), _, _) => ros_name(n),
                (None, Some(scene), _) => ros_name(scene),
                (None, None, 1) => values[0].0.clone(),
                (None, None, _) => "semapp".into(),
            };
            let path = args.out.join(format!("{base}.bag"));
            // In the bag, topics are named by grid (the base name names the file).
            let topics: Vec<(String, CellValues)> = grids
                .iter()
                .zip(values)
                .map(|((own, _), (_, v))| (own.clone(), v))
                .collect();
            write_bag(&path, &topics, &placement, &args.frame_id, Stamp::default())?;
            let list: Vec<String> = topics.iter().map(|(n, _)| format!("/semapp/{n}")).collect();
            println!("{}: {}", path.display(), list.join(", "));
        }
    }
    Ok(())
}
