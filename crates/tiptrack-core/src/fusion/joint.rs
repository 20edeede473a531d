//! Joint error covariance of all local tracks, kept over the union of their update times
//! (fusion-math.md §1.2): between events P_ij ← Φ P_ij Φ' + Q (the process noise is common);
//! at a sensor-i update P_ij ← (I − K_iH_i) P_ij (j ≠ i), P_ii ← (I − K_iH_i) P_ii (·)' + K_i R_i K_i'.
//!
//! Initialisation. A local tracker starts from its first measurement: x = [z; 0], P = diag(R, V).
//! That is the exact update of a shared prior "position unknown (infinite variance), derivatives
//! zero with variance V" with gain K = H' (the limit of an infinite position variance), so
//! (I − KH) = A₀ = I − H'H and K R K' = H'RH. The shared prior is kept as an extra index `S`
//! (after the sensors): its error is common to every tracker that starts from it, which gives the
//! exact initial cross-covariances P_ij = A₀ P_0j. Its position block is infinite, but A₀ removes
//! it from every product, so it is stored as 0 and never read. V is taken from the first
//! initialising track; the prior then grows with Q while each tracker restarts from V, a mismatch
//! of q·Δt/V (≈ 1e-4 for the usual start-up spread of a few tens of ms).
//!
//! Once every sensor has started, the prior is retired: it only ever feeds `init_sensor`, and
//! keeping it would cost 4 of the 10 blocks (3 sensors) on every event. A tracker that restarts
//! after that (a new tracker for a lost sensor) is taken as independent of the others: its
//! position is its own measurement and its derivatives a fresh guess of variance V, while the old
//! prior would by then have grown by q·t and no longer describe that guess. So P_ij = 0 (j ≠ i)
//! and P_ii = the track's own P.

use super::blocks::{left_minus_gain_r, sub_gain_cols, sub_gain_rows, sub_outer_gain};
use crate::filters::symmetrize;
use crate::models::{MotionModel, Position};
use crate::{Matrix, Nanos};

/// Symmetric block matrix over `S` sensors plus the shared prior, upper triangle packed by
/// columns: the sensors' blocks come first and the prior's column (S + 1 blocks) last, so that
/// once the prior is retired the live blocks are one slice.
#[derive(Debug, PartialEq, Default)]
pub struct JointCovariance<const N: usize> {
    sensors: usize,
    t_ns: Option<Nanos>,
    /// Which of the `S + 1` indices hold a track (index `S` is the prior).
    active: Vec<bool>,
    /// Every sensor has started and the prior is no longer kept (see the module doc).
    prior_retired: bool,
    blocks: Vec<Matrix<N, N>>,
}

impl<const N: usize> Clone for JointCovariance<N> {
    fn clone(&self) -> Self {
        Self { sensors: self.sensors, t_ns: self.t_ns, active: self.active.clone(), prior_retired: self.prior_retired, blocks: self.blocks.clone() }
    }
    /// Reuses the allocation: checkpoints are copied once per event.
    fn clone_from(&mut self, o: &Self) {
        self.sensors = o.sensors;
        self.t_ns = o.t_ns;
        self.active.clone_from(&o.active);
        self.prior_retired = o.prior_retired;
        self.blocks.clone_from(&o.blocks);
    }
}

impl<const N: usize> JointCovariance<N> {
    pub fn new(sensors: usize) -> Self {
        let k = sensors + 1;
        Self { sensors, t_ns: None, active: vec![false; k], prior_retired: false, blocks: vec![Matrix::<N, N>::zeros(); k * (k + 1) / 2] }
    }

    pub fn sensors(&self) -> usize {
        self.sensors
    }

    /// The time all blocks refer to (`None` before the first track).
    pub fn time(&self) -> Option<Nanos> {
        self.t_ns
    }

    pub fn is_initialised(&self, sensor: usize) -> bool {
        self.active[sensor]
    }

    fn prior(&self) -> usize {
        self.sensors
    }

    fn index(&self, i: usize, j: usize) -> usize {
        debug_assert!(i <= j);
        j * (j + 1) / 2 + i
    }

    /// How many leading blocks are live: the sensors' alone once the prior is retired.
    fn live_blocks(&self) -> usize {
        let k = if self.prior_retired { self.sensors } else { self.sensors + 1 };
        k * (k + 1) / 2
    }

    /// P_ij = E[e_i e_j'] (sensor index `S` is the shared prior).
    pub fn block(&self, i: usize, j: usize) -> Matrix<N, N> {
        if i <= j {
            self.blocks[self.index(i, j)]
        } else {
            self.blocks[self.index(j, i)].transpose()
        }
    }

    fn set_block(&mut self, i: usize, j: usize, b: Matrix<N, N>) {
        if i <= j {
            let k = self.index(i, j);
            self.blocks[k] = b;
        } else {
            let k = self.index(j, i);
            self.blocks[k] = b.transpose();
        }
    }

    /// P_ij ← Φ P_ij Φ' + Q over [time, t_ns] for every pair of active indices.
    pub fn predict(&mut self, model: &dyn MotionModel<N>, t_ns: Nanos) {
        let t0 = self.t_ns.unwrap_or(t_ns);
        let dt = t_ns - t0;
        debug_assert!(dt >= 0, "joint covariance predicted backwards by {dt} ns");
        self.t_ns = Some(t_ns);
        if dt == 0 {
            return;
        }
        let k = self.sensors + 1;
        for i in 0..k {
            if !self.active[i] {
                continue;
            }
            for j in i..k {
                if self.active[j] {
                    let idx = self.index(i, j);
                    self.blocks[idx] = model.predict_covariance_over(&self.blocks[idx], t0, t_ns);
                }
            }
        }
    }

    /// `prev` predicted to `t_ns` into `self` (the state after the next event, in the reorder
    /// buffer): the live blocks are written once, with one batched model call, and not copied
    /// first. Same numbers as `clone_from(prev)` and `predict`.
    pub fn predict_from(&mut self, prev: &Self, model: &dyn MotionModel<N>, t_ns: Nanos) {
        let t0 = prev.t_ns.unwrap_or(t_ns);
        let dt = t_ns - t0;
        debug_assert!(dt >= 0, "joint covariance predicted backwards by {dt} ns");
        self.sensors = prev.sensors;
        self.t_ns = Some(t_ns);
        self.active.clone_from(&prev.active);
        self.prior_retired = prev.prior_retired;
        // Sized once per recycled state; the blocks past `live` are never read.
        self.blocks.resize(prev.blocks.len(), Matrix::<N, N>::zeros());
        let live = prev.live_blocks();
        if dt == 0 {
            self.blocks[..live].copy_from_slice(&prev.blocks[..live]);
        } else {
            model.predict_covariances_over(&prev.blocks[..live], &mut self.blocks[..live], t0, t_ns);
        }
    }

    /// A tracker (re)starts from its measurement, covariance `r`, with derivative prior taken
    /// from `p_track` the first time: P_ij = A₀ P_0j, P_ii = A₀ P_00 A₀' + H'RH (see module doc).
    /// After the prior is retired: P_ij = 0, P_ii = `p_track`.
    pub fn init_sensor(&mut self, sensor: usize, r: &Matrix<3, 3>, p_track: &Matrix<N, N>) {
        let prior = self.prior();
        if self.prior_retired {
            for j in 0..self.sensors {
                if j != sensor {
                    self.set_block(sensor, j, Matrix::<N, N>::zeros());
                }
            }
            self.set_block(sensor, sensor, *p_track);
            self.active[sensor] = true;
            return;
        }
        let h = Position::matrix::<N>();
        let a0 = Matrix::<N, N>::identity() - h.transpose() * h;
        if !self.active[prior] {
            self.set_block(prior, prior, a0 * p_track * a0.transpose());
            self.active[prior] = true;
        }
        self.active[sensor] = false;
        for j in 0..=self.sensors {
            if j != sensor && self.active[j] {
                let b = a0 * self.block(prior, j);
                self.set_block(sensor, j, b);
            }
        }
        let p00 = self.block(prior, prior);
        self.set_block(sensor, sensor, a0 * p00 * a0.transpose() + h.transpose() * r * h);
        self.active[sensor] = true;
        if self.active[..self.sensors].iter().all(|&a| a) {
            self.active[prior] = false;
            self.prior_retired = true;
        }
    }

    /// The fusion center's fallback after a gap in a sensor's track sequence (center.rs): the
    /// sensor's block becomes its track's own covariance `p_track` and its cross-covariances with
    /// every other index (the prior included) 0. P_ii is then exact from here on (it depends only
    /// on the sensor's own updates); the cross blocks are not, until the error of the 0 guess has
    /// decayed through the sensor's updates (the center tracks that bound and fuses the sensor by
    /// covariance intersection meanwhile).
    pub fn reset_sensor(&mut self, sensor: usize, p_track: &Matrix<N, N>) {
        for j in 0..=self.sensors {
            if j != sensor && self.active[j] {
                self.set_block(sensor, j, Matrix::<N, N>::zeros());
            }
        }
        self.set_block(sensor, sensor, *p_track);
        self.active[sensor] = true;
        if !self.prior_retired && self.active[..self.sensors].iter().all(|&a| a) {
            self.active[self.sensors] = false;
            self.prior_retired = true;
        }
    }

    /// `update_sensor` for a position measurement (H = [I 0]), with only the gain K (N×3): then
    /// A B = B − K B_top (B_top = B's first 3 rows) and B A' = B − B_left K' (B_left = its first
    /// 3 columns), half the multiplications of a general A B, applied in place to the stored block.
    pub fn update_sensor_position(&mut self, sensor: usize, k: &Matrix<N, 3>, krk: &Matrix<N, N>) {
        self.update_position_cross(sensor, k);
        let idx = self.index(sensor, sensor);
        let p = &mut self.blocks[idx];
        sub_gain_rows(p, k);
        sub_gain_cols(p, k);
        *p += krk;
        symmetrize(p);
    }

    /// `update_sensor_position` from R itself, with no K R K': with X = A P_ii,
    /// A P_ii A' + K R K' = X − (X_left − K R) K', since X_left = P_left − K P_top,left and the
    /// K (P_top,left + R) K' terms combine (the Joseph form expanded, as in the local tracker).
    pub fn update_sensor_position_r(&mut self, sensor: usize, k: &Matrix<N, 3>, r: &Matrix<3, 3>) {
        self.update_position_cross(sensor, k);
        let idx = self.index(sensor, sensor);
        let p = &mut self.blocks[idx];
        sub_gain_rows(p, k);
        let w = left_minus_gain_r(p, k, r);
        sub_outer_gain(p, &w, k);
        symmetrize(p);
    }

    /// P_ij ← A P_ij (j ≠ i) for a position update, in place.
    fn update_position_cross(&mut self, sensor: usize, k: &Matrix<N, 3>) {
        for j in 0..=self.sensors {
            if j != sensor && self.active[j] {
                // Stored above the diagonal is P_ij (A P_ij), below it P_ji (P_ji A').
                if sensor <= j {
                    let idx = self.index(sensor, j);
                    sub_gain_rows(&mut self.blocks[idx], k);
                } else {
                    let idx = self.index(j, sensor);
                    sub_gain_cols(&mut self.blocks[idx], k);
                }
            }
        }
    }

    /// Sensor-i update with A = I − K_iH_i and K_iR_iK_i'.
    pub fn update_sensor(&mut self, sensor: usize, a: &Matrix<N, N>, krk: &Matrix<N, N>) {
        for j in 0..=self.sensors {
            if j != sensor && self.active[j] {
                let b = a * self.block(sensor, j);
                self.set_block(sensor, j, b);
            }
        }
        let pii = self.block(sensor, sensor);
        let mut p = a * pii * a.transpose() + krk;
        p = 0.5 * (p + p.transpose());
        self.set_block(sensor, sensor, p);
    }
}
