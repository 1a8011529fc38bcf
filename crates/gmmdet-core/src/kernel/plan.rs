//! Which path scores a chunk, and with which loop widths: every decision of the kernel, made
//! from the model's shape, the chunk's size `m`, the lane count `L` and the core's L2 only (never
//! from values), so the same frame always takes the same path and scores bit-identically.
//!
//! A chunk is `m / L` whole tiles and a partial tile of `r = m % L` detections:
//!
//! | path ([`Path`]) | condition | functions |
//! |---|---|---|
//! | `WholeTiles` | `r == 0` | `detection_lanes::class_values` on every tile |
//! | `ComponentLanes` | `0 < r <= `[`Plan`]`::component_lane_max` (the cost model, [`Plan::new`]) and (`m < L`, or both packings fit the L2: [`cache::core_l2`]) | `component_lanes::score` on the partial tile, `detection_lanes::class_values` on the whole tiles |
//! | `Quad` | otherwise, `m > L` and `r <= L / 4` | `detection_lanes::spread_quad`, then the quad rides with the first tile group in `detection_lanes::class_values` |
//! | `OwnTile` | otherwise | `detection_lanes::class_values` on the partial tile as one more tile (its empty lanes are zero) |
//!
//! Loop widths per instruction set (how many tiles share one pass over a component, how many
//! detections share one pass over the model) are the rows of [`TUNING`].
//!
//! The paths sum in different orders, so a row can differ in its last bits between a frame in
//! which it falls in a partial tile and one in which it does not (well inside the kernel's
//! bound against the f64 reference).

use super::cache;
use super::pack::{packed_len, ClassParams};
use super::simd::lane_fmas;

/// How a chunk's partial tile (its last `m % L` detections) is scored.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Path {
    /// The chunk is whole tiles.
    WholeTiles,
    /// With components as the lanes (`component_lanes.rs`), where the cost model says it is
    /// cheaper than a tile.
    ComponentLanes,
    /// Else, of at most `L / 4` detections after whole tiles, as a quad (a lane vector of four
    /// columns for each detection) riding with the first tile group: one FMA per packed row
    /// while the component's factor is in L1 for the whole tiles anyway. (Where the
    /// component-lane packing fits the L2 that path keeps these frames: measured faster for the
    /// short column blocks of small models, docs/performance.md.)
    Quad,
    /// As a tile of its own.
    OwnTile,
}

impl Path {
    /// Tiles scored on the detection lanes for a chunk of `m` in tiles of `lanes` (the partial
    /// tile counts only when it is a tile of its own).
    pub(crate) fn lane_tiles(self, m: usize, lanes: usize) -> usize {
        match self {
            Path::WholeTiles | Path::OwnTile => m.div_ceil(lanes),
            Path::ComponentLanes | Path::Quad => m / lanes,
        }
    }
}

/// Loop widths of one lane count, each chosen so the accumulators fit the register file
/// (32 vector registers with 16 lanes, 16 with 8) with room for broadcasts and a load.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Tuning {
    pub lanes: usize,
    /// Tiles per group of the detection-lane product: six with 16 lanes (24 accumulators, the
    /// row's four broadcasts and one load, one quad's accumulator and row), else two. More
    /// tiles per group amortise the broadcasts and the factor's trip through L1.
    pub tiles_per_group: usize,
    /// Detections per pass of the component-lane product's held order, by column blocks
    /// (index `NB - 1`, `NB <= HELD_BLOCKS`): `NB` accumulators each, at most four.
    pub held_pass: [usize; HELD_BLOCKS],
    /// Detections per pass of the streamed order: a model larger than L2 streams once per pass.
    pub streamed_pass: usize,
    /// `SPLIT` of the streamed order for a pass of `R` detections (index `R`): the rows of a
    /// step accumulate in `R SPLIT` chains, so a short pass is not bound by FMA latency.
    pub streamed_split: [usize; 9],
}

/// One row per lane count; [`tuning`] picks it.
pub(crate) const TUNING: [Tuning; 2] = [
    Tuning {
        lanes: 16,
        tiles_per_group: 6,
        held_pass: [4, 4, 4, 4],
        streamed_pass: 8,
        streamed_split: [0, 4, 4, 4, 4, 2, 2, 2, 2],
    },
    Tuning {
        lanes: 8,
        tiles_per_group: 2,
        held_pass: [4, 4, 2, 2],
        streamed_pass: 4,
        streamed_split: [0, 4, 4, 2, 2, 2, 2, 2, 2],
    },
];

/// The row of [`TUNING`] for `lanes` (16 or 8: every [`super::Isa`] has one).
pub(crate) const fn tuning(lanes: usize) -> &'static Tuning {
    if lanes == 16 {
        &TUNING[0]
    } else {
        &TUNING[1]
    }
}

/// Models of at most this many column blocks take the component-lane product's held order
/// (every block's accumulators in registers); larger ones the streamed order.
pub(crate) const HELD_BLOCKS: usize = 4;

/// Whether the component-lane product of a model padded to `dp` dimensions takes the held
/// order.
pub(crate) fn held(dp: usize) -> bool {
    dp <= 4 * HELD_BLOCKS
}

/// The decisions for one model on one instruction set and core.
#[derive(Debug, Clone)]
pub(crate) struct Plan {
    lanes: usize,
    /// Partial tiles of at most this many detections are cheaper on the component-lane path.
    component_lane_max: usize,
    /// Bytes of both packings of the factors (detection-lane and component-lane).
    footprint: usize,
    /// The L2 of the core this kernel runs on.
    l2: usize,
}

impl Plan {
    /// The plan for `classes` (dimension `dim`, padded `dp`) on `lanes` lanes, on this core.
    pub(crate) fn new(classes: &[ClassParams], dim: usize, dp: usize, lanes: usize) -> Self {
        Self::with_l2(classes, dim, dp, lanes, cache::core_l2())
    }

    /// [`Plan::new`] as on a core with `l2` bytes of L2.
    ///
    /// Cost model: vector FMAs of a partial tile either way, a whole tile of detection lanes
    /// (`slots * lane_fmas(dim)`) against, per detection, every component group's packed rows
    /// times a margin for the component-lane path's centring and loads per FMA. The margins
    /// (6/5 held, 33/20 streamed) put the limit at or just below the break-even measured on the
    /// benchmark models (docs/performance.md, "component-lane limit").
    ///
    /// The L2 condition: a frame's whole tiles have just streamed the detection-lane packing
    /// through L2; the component-lane packing after them must still be there, else it streams
    /// from L3 with each line feeding only a few FMAs, and the quad is cheaper.
    pub(crate) fn with_l2(
        classes: &[ClassParams],
        dim: usize,
        dp: usize,
        lanes: usize,
        l2: usize,
    ) -> Self {
        let slots: usize = classes.iter().map(|c| c.k).sum();
        let plen = packed_len(dp);
        let groups = slots.div_ceil(lanes / 4);
        let (num, den) = if held(dp) { (6, 5) } else { (33, 20) };
        let per_detection = (groups * (plen / 4) * num / den).max(1);
        let component_lane_max = (slots * lane_fmas(dim) / per_detection).min(lanes - 1);
        Self {
            lanes,
            component_lane_max,
            footprint: 2 * slots * plen * std::mem::size_of::<f32>(),
            l2,
        }
    }

    /// How a chunk of `m` detections scores its partial tile (the module doc's table).
    pub(crate) fn path(&self, m: usize) -> Path {
        let l = self.lanes;
        let rest = m % l;
        if rest == 0 {
            Path::WholeTiles
        } else if rest <= self.component_lane_max && (m < l || self.footprint <= self.l2) {
            Path::ComponentLanes
        } else if m > l && rest <= l / 4 {
            Path::Quad
        } else {
            Path::OwnTile
        }
    }

    /// Bytes of both packings (tests set the L2 around it).
    #[cfg(test)]
    pub(crate) fn footprint(&self) -> usize {
        self.footprint
    }

    /// Decides again as on a core with `l2` bytes of L2 (0: only frames without a whole tile
    /// take the component-lane path; tests force the quad with it).
    #[cfg(test)]
    pub(crate) fn assume_core_l2(&mut self, l2: usize) {
        self.l2 = l2;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_lane_count_has_its_tuning_row() {
        for (row, lanes) in TUNING.iter().zip([16, 8]) {
            assert_eq!(tuning(lanes), row);
            assert_eq!(row.lanes, lanes);
            assert!((1..=6).contains(&row.tiles_per_group));
            assert!(row.held_pass.iter().all(|&p| (1..=4).contains(&p)));
            assert!((1..=8).contains(&row.streamed_pass));
        }
    }
}
