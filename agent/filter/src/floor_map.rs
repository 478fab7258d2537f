//! The floor: walls as segments, the walkable bounds, and a uniform grid over the walls so that a
//! short segment (a particle's step, a line-of-sight test within a cluster) only looks at the walls
//! near it instead of all of them.

use crate::geometry::segments_intersect;
use coloc_types::P2;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Grid cell of the maps built from a [`FloorSpec`], m: about a stride, so a step checks few walls.
pub const FLOOR_CELL_M: f64 = 2.0;

/// A floor as a file describes it (a scenario's or a site's `[floor]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FloorSpec {
    /// `[x_min, y_min, x_max, y_max]` of the walkable area.
    pub bounds_m: [f64; 4],
    /// Walls as single segments.
    #[serde(default)]
    pub walls_m: Vec<[P2; 2]>,
    /// Each polyline is a chain of walls through its points.
    #[serde(default)]
    pub polylines_m: Vec<Vec<P2>>,
    /// Where magnetic north points in the map frame, counter-clockwise from +x.
    pub magnetic_north_rad: f64,
}

impl FloorSpec {
    /// The walls and the polylines' segments, walls first.
    pub fn all_walls_m(&self) -> Vec<[P2; 2]> {
        let mut walls = self.walls_m.clone();
        for line in &self.polylines_m {
            walls.extend(line.windows(2).map(|w| [w[0], w[1]]));
        }
        walls
    }

    /// The indexed map the filters walk on.
    pub fn floor_map(&self) -> Result<FloorMap, MapError> {
        FloorMap::new(self.all_walls_m(), self.bounds_m, FLOOR_CELL_M)
    }
}

/// A floor map that cannot be used.
#[derive(Debug, Error, PartialEq)]
pub enum MapError {
    /// Bounds that are not finite or not increasing.
    #[error("the walkable bounds are empty or not finite: {0:?}")]
    BadBounds([f64; 4]),
    /// A wall with a non-finite or zero-length segment.
    #[error("wall {index} has a non-finite or zero-length segment")]
    BadWall {
        /// Its index among the walls.
        index: usize,
    },
    /// A grid cell that is not a positive finite length.
    #[error("grid cell size must be positive and finite, got {0}")]
    BadCell(f64),
    /// Bounds so large for the cell that the wall grid would not fit in memory.
    #[error(
        "the walkable bounds {bounds_m:?} need {cells:.3e} grid cells of {cell_m} m; at most {MAX_GRID_CELLS} are allowed"
    )]
    TooLarge {
        /// The bounds, m.
        bounds_m: [f64; 4],
        /// The cell side, m.
        cell_m: f64,
        /// The cells they need.
        cells: f64,
    },
}

/// The most cells a wall grid may have: 16 Mi cells (≈ 400 MB of empty lists), at 2 m cells
/// about 64 km², far beyond any building.
pub const MAX_GRID_CELLS: usize = 1 << 24;

/// Walls as segments, indexed by a uniform grid, and the walkable bounds.
#[derive(Debug, Clone)]
pub struct FloorMap {
    walls_m: Vec<[P2; 2]>,
    /// `[x_min, y_min, x_max, y_max]`: the area a pedestrian can be in.
    bounds_m: [f64; 4],
    cell_m: f64,
    cols: usize,
    rows: usize,
    /// For each grid cell, the walls whose bounding box overlaps it.
    cells: Vec<Vec<u32>>,
    /// Each wall's bounding box `[x_min, y_min, x_max, y_max]`.
    boxes_m: Vec<[f64; 4]>,
}

impl FloorMap {
    /// Checks and indexes `walls_m` inside `bounds_m` (`[x_min, y_min, x_max, y_max]`), with grid cells of `cell_m`.
    pub fn new(walls_m: Vec<[P2; 2]>, bounds_m: [f64; 4], cell_m: f64) -> Result<Self, MapError> {
        let [x0, y0, x1, y1] = bounds_m;
        if !bounds_m.iter().all(|v| v.is_finite()) || x1 <= x0 || y1 <= y0 {
            return Err(MapError::BadBounds(bounds_m));
        }
        if !(cell_m.is_finite() && cell_m > 0.0) {
            return Err(MapError::BadCell(cell_m));
        }
        for (index, w) in walls_m.iter().enumerate() {
            let finite = w.iter().flatten().all(|v| v.is_finite());
            if !finite || w[0] == w[1] {
                return Err(MapError::BadWall { index });
            }
        }
        let (cols_f, rows_f) = (
            ((x1 - x0) / cell_m).ceil().max(1.0),
            ((y1 - y0) / cell_m).ceil().max(1.0),
        );
        // Checked in f64 before any cast: a cast would saturate and the allocation abort.
        if cols_f * rows_f > MAX_GRID_CELLS as f64 {
            return Err(MapError::TooLarge {
                bounds_m,
                cell_m,
                cells: cols_f * rows_f,
            });
        }
        let (cols, rows) = (cols_f as usize, rows_f as usize);
        let boxes_m = walls_m
            .iter()
            .map(|[a, b]| [a[0].min(b[0]), a[1].min(b[1]), a[0].max(b[0]), a[1].max(b[1])])
            .collect();
        let mut map = FloorMap {
            boxes_m,
            walls_m,
            bounds_m,
            cell_m,
            cols,
            rows,
            cells: vec![Vec::new(); cols * rows],
        };
        for (i, w) in map.walls_m.iter().enumerate() {
            let (c0, r0, c1, r1) = map.cell_range(w[0], w[1]);
            for r in r0..=r1 {
                for c in c0..=c1 {
                    map.cells[r * cols + c].push(i as u32);
                }
            }
        }
        Ok(map)
    }

    /// The walls, m.
    pub fn walls_m(&self) -> &[[P2; 2]] {
        &self.walls_m
    }

    /// `[x_min, y_min, x_max, y_max]`, m.
    pub fn bounds_m(&self) -> [f64; 4] {
        self.bounds_m
    }

    /// Whether `p` is inside the bounds.
    pub fn contains(&self, p: P2) -> bool {
        let [x0, y0, x1, y1] = self.bounds_m;
        p[0] >= x0 && p[0] <= x1 && p[1] >= y0 && p[1] <= y1
    }

    /// Grid cells covered by the bounding box of `a`–`b`, clamped to the grid (walls outside the
    /// bounds land in the border cells, so nothing is missed).
    fn cell_range(&self, a: P2, b: P2) -> (usize, usize, usize, usize) {
        let clamp = |v: f64, origin: f64, n: usize| -> usize {
            let i = ((v - origin) / self.cell_m).floor();
            if i.is_nan() || i < 0.0 {
                0
            } else {
                (i as usize).min(n - 1)
            }
        };
        let (x0, y0) = (self.bounds_m[0], self.bounds_m[1]);
        (
            clamp(a[0].min(b[0]), x0, self.cols),
            clamp(a[1].min(b[1]), y0, self.rows),
            clamp(a[0].max(b[0]), x0, self.cols),
            clamp(a[1].max(b[1]), y0, self.rows),
        )
    }

    /// Whether the segment `a`–`b` touches any wall.
    pub fn crosses_wall(&self, a: P2, b: P2) -> bool {
        let (c0, r0, c1, r1) = self.cell_range(a, b);
        // Long segments cover many cells and would test the same wall repeatedly; a scan is cheaper.
        if (c1 - c0 + 1) * (r1 - r0 + 1) > 16 {
            return (0..self.walls_m.len()).any(|i| self.touches(i, a, b));
        }
        for r in r0..=r1 {
            for c in c0..=c1 {
                if self.cells[r * self.cols + c]
                    .iter()
                    .any(|&i| self.touches(i as usize, a, b))
                {
                    return true;
                }
            }
        }
        false
    }

    /// Whether wall `i` touches the segment `a`–`b`; a segment whose bounding box misses the
    /// wall's cannot, which four comparisons tell before the intersection test.
    #[inline]
    fn touches(&self, i: usize, a: P2, b: P2) -> bool {
        let [wx0, wy0, wx1, wy1] = self.boxes_m[i];
        if wx0 > a[0].max(b[0]) || wx1 < a[0].min(b[0]) || wy0 > a[1].max(b[1]) || wy1 < a[1].min(b[1]) {
            return false;
        }
        let w = &self.walls_m[i];
        segments_intersect(a, b, w[0], w[1])
    }

    /// Whether no wall lies between `a` and `b`.
    pub fn line_of_sight(&self, a: P2, b: P2) -> bool {
        !self.crosses_wall(a, b)
    }

    /// How many walls the segment `a`–`b` crosses (for the simulated radio world).
    pub fn walls_crossed(&self, a: P2, b: P2) -> usize {
        (0..self.walls_m.len()).filter(|&i| self.touches(i, a, b)).count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn room() -> FloorMap {
        // A 10 x 10 box with an inner wall at x = 5 from y = 0 to y = 8 (door gap at the top).
        let walls = vec![
            [[0.0, 0.0], [10.0, 0.0]],
            [[10.0, 0.0], [10.0, 10.0]],
            [[10.0, 10.0], [0.0, 10.0]],
            [[0.0, 10.0], [0.0, 0.0]],
            [[5.0, 0.0], [5.0, 8.0]],
        ];
        FloorMap::new(walls, [0.0, 0.0, 10.0, 10.0], 1.5).expect("valid map")
    }

    #[test]
    fn bounds_too_large_for_the_grid_are_an_error_not_an_abort() {
        let huge = FloorMap::new(Vec::new(), [0.0, 0.0, 1e12, 1e12], 2.0);
        assert!(matches!(huge, Err(MapError::TooLarge { .. })), "{huge:?}");
        assert!(FloorMap::new(Vec::new(), [0.0, 0.0, 2000.0, 2000.0], 2.0).is_ok());
    }

    #[test]
    fn grid_agrees_with_a_full_scan() {
        let map = room();
        let mut n = 0;
        for i in 0..40 {
            for j in 0..40 {
                let a = [0.1 + i as f64 * 0.245, 0.1 + j as f64 * 0.245];
                let b = [a[0] + 0.7 * (i as f64).cos(), a[1] + 0.7 * (j as f64).sin()];
                assert_eq!(map.crosses_wall(a, b), map.walls_crossed(a, b) > 0, "{a:?} {b:?}");
                n += usize::from(map.crosses_wall(a, b));
            }
        }
        assert!(n > 20, "the sample must include crossings, got {n}");
    }

    #[test]
    fn door_gap_is_open_and_wall_is_closed() {
        let map = room();
        assert!(map.crosses_wall([4.5, 4.0], [5.5, 4.0]));
        assert!(!map.crosses_wall([4.5, 9.0], [5.5, 9.0]));
        assert!(
            map.crosses_wall([4.5, 8.0], [5.5, 8.0]),
            "the wall's end point is part of the wall"
        );
        assert_eq!(map.walls_crossed([1.0, 4.0], [12.0, 4.0]), 2);
    }

    #[test]
    fn invalid_maps_are_errors() {
        assert_eq!(
            FloorMap::new(vec![], [0.0, 0.0, 0.0, 1.0], 1.0).unwrap_err(),
            MapError::BadBounds([0.0, 0.0, 0.0, 1.0])
        );
        let nan = vec![[[0.0, f64::NAN], [1.0, 1.0]]];
        assert_eq!(
            FloorMap::new(nan, [0.0, 0.0, 1.0, 1.0], 1.0).unwrap_err(),
            MapError::BadWall { index: 0 }
        );
        assert_eq!(
            FloorMap::new(vec![], [0.0, 0.0, 1.0, 1.0], 0.0).unwrap_err(),
            MapError::BadCell(0.0)
        );
    }
}
