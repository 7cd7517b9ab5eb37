//! What leaves semapp for other tools: grids in the formats robot stacks
//! load (nav2 `map_server` maps, nav2 costmap-filter masks for speed limits
//! and preferred lanes, ROS 1 bags of `nav_msgs/OccupancyGrid` messages),
//! and trained runs' weights as safetensors files for PyTorch ([`weights`]).
//!
//! Every format holds occupancy-grid values: integers 0..=100 per cell (-1,
//! unknown, is never written). [`CellValues`] turns a prior into them; the
//! writers place them in the world with a [`Placement`] (ROS's convention:
//! the origin is the pose of the lower-left cell, so the grid's top row is
//! the highest y).

pub mod nav2;
pub mod rosbag;
pub mod weights;

use crate::grid::Grid;
use crate::io::IoError;

#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error(transparent)]
    Io(#[from] IoError),
    #[error(transparent)]
    Models(#[from] crate::models::ModelsError),
    #[error("{0}")]
    Invalid(String),
}

type Result<T> = std::result::Result<T, ExportError>;

/// Where a grid lies in the world: metres per cell and the pose
/// `[x, y, yaw]` (metres, radians) of its lower-left cell's outer corner.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Placement {
    pub resolution: f64,
    pub origin: [f64; 3],
}

impl Placement {
    pub fn new(resolution: f64, origin: [f64; 3]) -> Result<Self> {
        if !(resolution.is_finite() && resolution > 0.0) {
            return Err(ExportError::Invalid(format!(
                "resolution {resolution} m per cell: must be positive"
            )));
        }
        if origin.iter().any(|v| !v.is_finite()) {
            return Err(ExportError::Invalid(format!(
                "origin {origin:?}: every coordinate must be finite"
            )));
        }
        Ok(Self { resolution, origin })
    }
}

/// Occupancy-grid values of a map, rows top first (as the grid and as an
/// image), each in 0..=100.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CellValues {
    pub width: usize,
    pub height: usize,
    pub values: Vec<u8>,
}

impl CellValues {
    /// A graded prior: `round(max_value * min(1, g / reference))`, where
    /// the reference is the `quantile` of the grid's positive cells (1: its
    /// maximum; lower quantiles saturate the few busiest cells so the rest
    /// keep more of the range). Cells at 0 stay 0.
    pub fn graded(grid: &Grid, max_value: u8, quantile: f64) -> Result<Self> {
        let reference = positive_quantile(grid, quantile)?;
        let values = grid
            .data()
            .iter()
            .map(|&g| match reference {
                Some(r) if g > 0.0 => (max_value as f64 * (g as f64 / r).min(1.0)).round() as u8,
                _ => 0,
            })
            .collect();
        Self::new(grid, max_value, values)
    }

    /// Preferred lanes: `max_value` minus [`CellValues::graded`], so the
    /// cells people use most cost least and cells nobody crossed cost
    /// `max_value`.
    pub fn preferred_lanes(grid: &Grid, max_value: u8, quantile: f64) -> Result<Self> {
        let mut v = Self::graded(grid, max_value, quantile)?;
        v.values.iter_mut().for_each(|x| *x = max_value - *x);
        Ok(v)
    }

    /// Speed limits in m/s for a nav2 speed filter of type 2 (absolute,
    /// `limit = base + multiplier * value` with base 0 and multiplier
    /// `step`): `clamp(round(speed / step), 1, 100)` where people passed,
    /// 0 (nav2: no limit) where nobody did (speed 0).
    pub fn speed_limits(speed: &Grid, step: f64) -> Result<Self> {
        if !(step.is_finite() && step > 0.0) {
            return Err(ExportError::Invalid(format!(
                "speed step {step} m/s: must be positive"
            )));
        }
        check_cells(speed, "a speed in m/s")?;
        let values = speed
            .data()
            .iter()
            .map(|&s| {
                if s > 0.0 {
                    (s as f64 / step).round().clamp(1.0, 100.0) as u8
                } else {
                    0
                }
            })
            .collect();
        Self::new(speed, 100, values)
    }

    fn new(grid: &Grid, max_value: u8, values: Vec<u8>) -> Result<Self> {
        if max_value > 100 {
            return Err(ExportError::Invalid(format!(
                "largest value {max_value}: occupancy grids hold 0..=100"
            )));
        }
        if grid.is_empty() {
            return Err(ExportError::Invalid("an empty grid".into()));
        }
        Ok(Self {
            width: grid.width(),
            height: grid.height(),
            values,
        })
    }

    /// The values in `nav_msgs/OccupancyGrid` order: rows bottom first.
    pub fn bottom_up(&self) -> Vec<u8> {
        self.values
            .chunks(self.width)
            .rev()
            .flatten()
            .copied()
            .collect()
    }
}

/// Refuses a grid with a cell that is not finite or below 0, naming it.
fn check_cells(grid: &Grid, what: &str) -> Result<()> {
    match grid
        .data()
        .iter()
        .enumerate()
        .find(|(_, v)| !v.is_finite() || **v < 0.0)
    {
        Some((i, v)) => Err(ExportError::Invalid(format!(
            "cell (col {}, row {}) is {v}: {what} must be finite and >= 0",
            i % grid.width(),
            i / grid.width()
        ))),
        None => Ok(()),
    }
}

/// The `q`-quantile (nearest rank) of the grid's positive cells; `None` for
/// a grid without any. Refuses non-finite or negative cells.
fn positive_quantile(grid: &Grid, q: f64) -> Result<Option<f64>> {
    if !(q > 0.0 && q <= 1.0) {
        return Err(ExportError::Invalid(format!(
            "quantile {q}: must be in (0, 1]"
        )));
    }
    check_cells(grid, "a prior")?;
    let mut positive: Vec<f32> = grid.data().iter().copied().filter(|&v| v > 0.0).collect();
    if positive.is_empty() {
        return Ok(None);
    }
    positive.sort_by(f32::total_cmp);
    let rank = ((q * positive.len() as f64).ceil() as usize).clamp(1, positive.len());
    Ok(Some(positive[rank - 1] as f64))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(w: usize, h: usize, data: &[f32]) -> Grid {
        Grid::from_vec(w, h, data.to_vec()).unwrap()
    }

    #[test]
    fn graded_values_scale_to_the_reference_and_saturate_above_it() {
        let g = grid(3, 2, &[0.0, 1.0, 2.0, 4.0, 3.0, 8.0]);
        let v = CellValues::graded(&g, 100, 1.0).unwrap();
        assert_eq!(v.values, [0, 13, 25, 50, 38, 100]);
        // The 0.8-quantile of the five positive cells is the 4th smallest, 4.
        let v = CellValues::graded(&g, 98, 0.8).unwrap();
        assert_eq!(v.values, [0, 25, 49, 98, 74, 98]);
        let lanes = CellValues::preferred_lanes(&g, 98, 0.8).unwrap();
        assert_eq!(lanes.values, [98, 73, 49, 0, 24, 0]);
        assert_eq!(
            CellValues::graded(&grid(2, 1, &[0.0, 0.0]), 98, 1.0)
                .unwrap()
                .values,
            [0, 0]
        );
    }

    #[test]
    fn speed_limits_are_steps_of_the_multiplier_and_zero_where_nobody_passed() {
        let g = grid(4, 1, &[0.0, 0.001, 1.25, 9.0]);
        let v = CellValues::speed_limits(&g, 0.05).unwrap();
        assert_eq!(v.values, [0, 1, 25, 100]);
    }

    #[test]
    fn rows_go_bottom_up_for_ros() {
        let v = CellValues {
            width: 2,
            height: 3,
            values: vec![1, 2, 3, 4, 5, 6],
        };
        assert_eq!(v.bottom_up(), [5, 6, 3, 4, 1, 2]);
    }

    #[test]
    fn bad_inputs_are_refused_with_the_cell() {
        let g = grid(2, 2, &[0.0, 1.0, f32::NAN, 1.0]);
        let e = CellValues::graded(&g, 98, 1.0).unwrap_err().to_string();
        assert!(e.contains("col 0, row 1"), "{e}");
        let neg = grid(2, 1, &[0.5, -1.0]);
        let e = CellValues::speed_limits(&neg, 0.05)
            .unwrap_err()
            .to_string();
        assert!(e.contains("col 1, row 0"), "{e}");
        assert!(CellValues::graded(&grid(1, 1, &[1.0]), 101, 1.0).is_err());
        assert!(CellValues::graded(&grid(1, 1, &[1.0]), 98, 0.0).is_err());
        assert!(CellValues::speed_limits(&grid(1, 1, &[1.0]), 0.0).is_err());
        assert!(Placement::new(0.0, [0.0; 3]).is_err());
        assert!(Placement::new(0.4, [f64::NAN, 0.0, 0.0]).is_err());
    }
}
