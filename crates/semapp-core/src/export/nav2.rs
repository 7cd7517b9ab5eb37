//! nav2 files: a `map_server` map (image + YAML) and the parameters of a
//! costmap filter (`filter_mask_server` + `costmap_filter_info_server`)
//! whose mask is such a map.
//!
//! How nav2 reads them back (`nav2_map_server/src/map_io.cpp`): the image's
//! top row is the map's highest y; in `raw` mode a grey pixel `p` in
//! 0..=100 is the value `p` (above 100: unknown); in `scale` mode
//! `occ = 1 - p / 255` (negate 0) becomes `rint(100 (occ - free) /
//! (occupied - free))` between the thresholds, so with `free_thresh: 0`
//! and `occupied_thresh: 1` the pixel `round(2.55 (100 - v))` gives back
//! `v` exactly. A `StaticLayer` with `trinary_costmap: false` turns a value
//! `v` below its `lethal_cost_threshold` (100) into the cost
//! `floor(254 v / 100)`, except `v = 99`, its `inscribed_obstacle_cost_value`;
//! a costmap filter's mask value `v` becomes `round(254 v / 100)`. Graded
//! priors therefore stop at 98 by default: no cell of a prior becomes an
//! obstacle.

use std::io::Cursor;
use std::path::{Path, PathBuf};

use super::{CellValues, ExportError, Placement, Result};
use crate::io::atomic_write;

/// How the map's image encodes its values.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MapMode {
    /// Grey level = value (exact, any viewer shows a dark image).
    Raw,
    /// Grey level = 255 (100 - value) / 100, rounded: white is free (exact too).
    Scale,
}

impl MapMode {
    fn name(self) -> &'static str {
        match self {
            MapMode::Raw => "raw",
            MapMode::Scale => "scale",
        }
    }

    fn pixel(self, value: u8) -> u8 {
        match self {
            MapMode::Raw => value,
            MapMode::Scale => (2.55 * (100.0 - value as f64)).round() as u8,
        }
    }
}

/// What a costmap filter does with its mask.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Filter {
    /// nav2's speed filter, type 2 (absolute): `limit = multiplier * value`
    /// m/s, value 0 = no limit.
    SpeedLimit { multiplier: f64 },
    /// nav2's keepout filter, type 0, with graded values: preferred lanes.
    Lanes,
}

/// The files written for one map.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Nav2Files {
    pub image: PathBuf,
    pub yaml: PathBuf,
    /// The filter's parameters (filters only).
    pub params: Option<PathBuf>,
}

/// Writes `dir/name.png` and `dir/name.yaml`, a map `map_server` loads.
pub fn write_map(
    values: &CellValues,
    placement: &Placement,
    mode: MapMode,
    dir: &Path,
    name: &str,
) -> Result<Nav2Files> {
    check_name(name)?;
    let image = dir.join(format!("{name}.png"));
    let yaml = dir.join(format!("{name}.yaml"));
    let pixels: Vec<u8> = values.values.iter().map(|&v| mode.pixel(v)).collect();
    let img = image::GrayImage::from_raw(values.width as u32, values.height as u32, pixels)
        .ok_or_else(|| ExportError::Invalid("values do not fill the grid".into()))?;
    let mut png = Cursor::new(Vec::new());
    img.write_to(&mut png, image::ImageFormat::Png)
        .map_err(|e| ExportError::Invalid(format!("{}: {e}", image.display())))?;
    let (free, occupied) = match mode {
        MapMode::Raw => (0.25, 0.65),
        MapMode::Scale => (0.0, 1.0),
    };
    let [x, y, yaw] = placement.origin;
    let text = format!(
        "# Written by semapp: values 0..=100 per cell, the top image row is the highest y.\n\
         image: {name}.png\n\
         mode: {}\n\
         resolution: {}\n\
         origin: [{x}, {y}, {yaw}]\n\
         negate: 0\n\
         occupied_thresh: {occupied}\n\
         free_thresh: {free}\n",
        mode.name(),
        placement.resolution,
    );
    atomic_write(&image, png.get_ref())?;
    atomic_write(&yaml, text.as_bytes())?;
    Ok(Nav2Files {
        image,
        yaml,
        params: None,
    })
}

/// Writes a filter's mask (`dir/name.png`, `dir/name.yaml`, raw mode) and
/// `dir/name_params.yaml`: the parameters of nav2's `filter_mask_server`
/// (serving the mask on `/name`) and `costmap_filter_info_server`.
pub fn write_filter(
    values: &CellValues,
    placement: &Placement,
    filter: Filter,
    dir: &Path,
    name: &str,
) -> Result<Nav2Files> {
    let (kind, base, multiplier) = match filter {
        Filter::SpeedLimit { multiplier } => (2, 0.0, multiplier),
        Filter::Lanes => (0, 0.0, 1.0),
    };
    if !(multiplier.is_finite() && multiplier > 0.0) {
        return Err(ExportError::Invalid(format!(
            "filter multiplier {multiplier}: must be positive"
        )));
    }
    let files = write_map(values, placement, MapMode::Raw, dir, name)?;
    let params = dir.join(format!("{name}_params.yaml"));
    let text = format!(
        "# nav2 costmap filter written by semapp ({what}).\n\
         filter_mask_server:\n  ros__parameters:\n    topic_name: /{name}\n    frame_id: map\n    \
         yaml_filename: {name}.yaml\n\
         costmap_filter_info_server:\n  ros__parameters:\n    type: {kind}\n    \
         filter_info_topic: /{name}_info\n    mask_topic: /{name}\n    base: {base:?}\n    \
         multiplier: {multiplier:?}\n",
        what = match filter {
            Filter::SpeedLimit { .. } => "speed limit = multiplier * value m/s, 0 = no limit",
            Filter::Lanes => "keepout filter with graded values: low where people walk",
        }
    );
    atomic_write(&params, text.as_bytes())?;
    Ok(Nav2Files {
        params: Some(params),
        ..files
    })
}

/// File and topic names: a letter, then letters, digits and `_` (what a
/// ROS name may hold besides its `/` separators).
pub(super) fn check_name(name: &str) -> Result<()> {
    let ok = !name.is_empty()
        && name.chars().next().is_some_and(|c| c.is_ascii_alphabetic())
        && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_');
    if ok {
        Ok(())
    } else {
        Err(ExportError::Invalid(format!(
            "name {name:?}: use a letter, then letters, digits or '_' (a ROS name)"
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// nav2's scale-mode rule, as map_io.cpp has it (negate 0).
    fn nav2_scale(p: u8, free: f64, occupied: f64) -> i32 {
        let occ = 1.0 - p as f64 / 255.0;
        if occupied < occ {
            100
        } else if occ < free {
            0
        } else {
            ((occ - free) / (occupied - free) * 100.0).round_ties_even() as i32
        }
    }

    #[test]
    fn both_modes_give_every_value_back_under_nav2s_rules() {
        for v in 0..=100u8 {
            assert_eq!(nav2_scale(MapMode::Scale.pixel(v), 0.0, 1.0), v as i32);
            assert_eq!(MapMode::Raw.pixel(v), v);
        }
    }

    #[test]
    fn names_that_are_not_ros_names_are_refused() {
        assert!(check_name("coupa3_occupancy").is_ok());
        for bad in ["", "3d", "a b", "../x", "a/b", "tiny-courtyard"] {
            assert!(check_name(bad).is_err(), "{bad}");
        }
    }
}
