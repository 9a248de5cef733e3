//! Kalman filters on nalgebra (docs/method.md §3 and 4).
//!
//! [`BoxKalman`] is ByteTrack's constant-velocity filter over
//! `(x, y, a, h, x', y', a', h')`. Its horizontal coordinate is either the
//! box centre in pixels (planar, ByteTrack's own filter) or the unwrapped
//! longitude theta in radians (TCMM); in the cylindrical case the horizontal
//! noise rows are converted from pixels to radians with `k = 2 pi / W`, so the
//! two filters are the same filter away from the seam.
//!
//! [`DepthKalman`] is the 1-D DTM filter over `(d_bar, d_bar')`.
//!
//! Skipped frames: predicting across a jump of `k` frame indices uses
//! `F(dt = k)` and the process noise of `k` single steps accumulated in
//! closed form, `sum_{i<k} F(i) Q F(i)^T` with `Q` taken at the height before
//! the prediction. For `k = 1` this is ByteTrack's predict exactly; for `k > 1`
//! it is what `k` one-frame predictions would give if the height stayed put,
//! at constant cost however long the gap.

use nalgebra::{Matrix2, Matrix4, SMatrix, SVector, Vector2, Vector4};

/// An 8-D vector: the box filter's state `(x, y, a, h, x', y', a', h')`
/// (docs/method.md §3).
pub type Vector8 = SVector<f64, 8>;
/// An 8x8 matrix: the box filter's full covariance.
pub type Matrix8 = SMatrix<f64, 8, 8>;

/// Smallest innovation variance the filters divide by. Zero noise scales are
/// legal (the paper sweeps them), and a filter that became certain must not
/// divide zero by zero.
const MIN_INNOVATION_VARIANCE: f64 = 1e-12;

/// `sum_{i<k} i` and `sum_{i<k} i^2`, the weights of the accumulated process
/// noise over a k-frame prediction.
#[inline]
fn gap_noise_weights(k: f64) -> (f64, f64) {
    (k * (k - 1.0) / 2.0, (k - 1.0) * k * (2.0 * k - 1.0) / 6.0)
}

/// Noise weights of ByteTrack's Kalman filter (`1/20`, `1/160`), the
/// cylindrical conversion factor and the paper's noise scale knobs.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct BoxKalman {
    /// `sigma_p = 1/20`: position standard deviations per pixel of box height.
    pub std_weight_position: f64,
    /// `sigma_v = 1/160`: velocity standard deviations per pixel of box height.
    pub std_weight_velocity: f64,
    /// Multiplies the horizontal rows: 1 for pixels, `2 pi / W` for radians.
    pub horizontal_scale: f64,
    /// Multiplies the process covariance Q.
    pub q_scale: f64,
    /// Multiplies the measurement covariance R.
    pub r_scale: f64,
}

/// Mean and covariance of the 8-D state. The covariance is kept as its four
/// (coordinate, velocity) blocks: with ByteTrack's diagonal noise and a
/// transition that couples a coordinate only with its own velocity, every
/// other entry is exactly zero for the whole life of a track (see
/// [`BoxKalman::predict`]). Row `i` holds `(P[i][i], P[i][i+4], P[i+4][i+4])`;
/// 96 bytes instead of 512 keeps an idle session with 50 tracks small.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct MotionState {
    /// `(x, y, a, h, x', y', a', h')`: horizontal coordinate (unwrapped longitude
    /// in radians, or box centre in pixels for a planar filter), vertical centre
    /// in pixels, aspect `w / h`, height in pixels, and their velocities per frame.
    pub mean: Vector8,
    /// The non-zero covariance entries; row `i` is `(P[i][i], P[i][i+4], P[i+4][i+4])`.
    pub covariance_blocks: SMatrix<f64, 4, 3>,
}

impl MotionState {
    /// The full 8x8 covariance.
    pub fn covariance(&self) -> Matrix8 {
        let mut p = Matrix8::zeros();
        for i in 0..4 {
            let b = &self.covariance_blocks;
            p[(i, i)] = b[(i, 0)];
            p[(i, i + 4)] = b[(i, 1)];
            p[(i + 4, i)] = b[(i, 1)];
            p[(i + 4, i + 4)] = b[(i, 2)];
        }
        p
    }
}

impl BoxKalman {
    /// A filter with ByteTrack's weights; `horizontal_scale` is 1 (planar) or
    /// `2 pi / W` (cylindrical), `q_scale` and `r_scale` multiply Q and R
    /// (`motion_q_scale`, `motion_r_scale`; docs/method.md §3).
    pub fn new(horizontal_scale: f64, q_scale: f64, r_scale: f64) -> Self {
        Self { std_weight_position: 1.0 / 20.0, std_weight_velocity: 1.0 / 160.0, horizontal_scale, q_scale, r_scale }
    }

    /// A new track from its first measurement `(x, y, a, h)`.
    pub fn initiate(&self, measurement: &Vector4<f64>) -> MotionState {
        let (sp, sv, k) = (self.std_weight_position, self.std_weight_velocity, self.horizontal_scale);
        let h = measurement[3];
        let std =
            [2.0 * sp * h * k, 2.0 * sp * h, 1e-2, 2.0 * sp * h, 10.0 * sv * h * k, 10.0 * sv * h, 1e-5, 10.0 * sv * h];
        let mut mean = Vector8::zeros();
        mean.fixed_rows_mut::<4>(0).copy_from(measurement);
        let covariance_blocks =
            SMatrix::<f64, 4, 3>::from_fn(|i, j| if j == 1 { 0.0 } else { std[i + 2 * j] * std[i + 2 * j] });
        MotionState { mean, covariance_blocks }
    }

    fn process_std(&self, h: f64) -> ([f64; 4], [f64; 4]) {
        let (sp, sv, k) = (self.std_weight_position, self.std_weight_velocity, self.horizontal_scale);
        ([sp * h * k, sp * h, 1e-2, sp * h], [sv * h * k, sv * h, 1e-5, sv * h])
    }

    fn measurement_std(&self, h: f64) -> [f64; 4] {
        let (sp, k) = (self.std_weight_position, self.horizontal_scale);
        [sp * h * k, sp * h, 1e-1, sp * h]
    }

    /// Predicts `frames` frames ahead (`frames >= 1`).
    ///
    /// Why not `F P F^T + Q` as matrix products: the initial covariance, Q
    /// and R are diagonal and F only couples a coordinate with its own
    /// velocity, so P only ever has entries within the four
    /// (coordinate, velocity) pairs; every other entry stays exactly zero.
    /// Working on those 2x2 blocks gives the same numbers as the dense
    /// products (the test `structured_filter_equals_dense_formulas` checks
    /// it) at a fraction of the cost, which the tracker's per-frame budget
    /// needs (the filter dominated a step before).
    pub fn predict(&self, state: &mut MotionState, frames: u64) {
        let dt = frames.max(1) as f64;
        let (pos_std, vel_std) = self.process_std(state.mean[3]);
        let (sum_i, sum_i2) = gap_noise_weights(dt);
        let (m, p) = (&mut state.mean, &mut state.covariance_blocks);
        for i in 0..4 {
            let (qp, qv) = (pos_std[i] * pos_std[i] * self.q_scale, vel_std[i] * vel_std[i] * self.q_scale);
            m[i] += dt * m[i + 4];
            let (pxx, pxv, pvv) = (p[(i, 0)], p[(i, 1)], p[(i, 2)]);
            p[(i, 0)] = pxx + dt * pxv + dt * (pxv + dt * pvv) + dt * qp + sum_i2 * qv;
            p[(i, 1)] = pxv + dt * pvv + sum_i * qv;
            p[(i, 2)] = pvv + dt * qv;
        }
    }

    /// The measurement-space mean and covariance `(H m, H P H^T + R)`.
    pub fn project(&self, state: &MotionState) -> (Vector4<f64>, Matrix4<f64>) {
        let std = self.measurement_std(state.mean[3]);
        let s = Matrix4::from_diagonal(&Vector4::from_fn(|i, _| {
            state.covariance_blocks[(i, 0)] + std[i] * std[i] * self.r_scale
        }));
        (state.mean.fixed_rows::<4>(0).into_owned(), s)
    }

    /// Corrects the state with a measurement. A periodic caller lifts the
    /// horizontal component to the prediction first. Per coordinate block,
    /// for the reason given at [`BoxKalman::predict`]: S is diagonal, so the
    /// gain `K = P H^T S^-1` and `P - K S K^T` reduce to scalar divisions.
    pub fn update(&self, state: &mut MotionState, measurement: &Vector4<f64>) {
        let std = self.measurement_std(state.mean[3]);
        let (m, p) = (&mut state.mean, &mut state.covariance_blocks);
        for i in 0..4 {
            let (pxx, pxv, pvv) = (p[(i, 0)], p[(i, 1)], p[(i, 2)]);
            let s = (pxx + std[i] * std[i] * self.r_scale).max(MIN_INNOVATION_VARIANCE);
            let (gx, gv) = (pxx / s, pxv / s);
            let innovation = measurement[i] - m[i];
            m[i] += gx * innovation;
            m[i + 4] += gv * innovation;
            p[(i, 0)] = pxx - gx * s * gx;
            p[(i, 1)] = pxv - gx * s * gv;
            p[(i, 2)] = pvv - gv * s * gv;
        }
    }
}

/// The DTM filter: weights `10/20` and `10/160` with floors (docs/method.md §4).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct DepthKalman {
    /// `sigma_p = 10/20 = 0.5`: depth standard deviations per unit of depth.
    pub std_weight_position: f64,
    /// `sigma_v = 10/160 = 0.0625`: depth-velocity standard deviations per unit of depth.
    pub std_weight_velocity: f64,
    /// `depth_q_scale`: multiplies Q_d.
    pub q_scale: f64,
    /// `depth_r_scale`: multiplies R_d.
    pub r_scale: f64,
}

/// `(d_bar, d_bar')` and its covariance, stored as `(P00, P01, P11)`.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct DepthState {
    /// `(d_bar, d_bar')`: filtered depth in the detector's unit, and its change per frame.
    pub mean: Vector2<f64>,
    /// Upper triangle of the covariance, `(P00, P01, P11)`.
    pub covariance_upper: nalgebra::Vector3<f64>,
}

impl DepthState {
    /// The full 2x2 covariance.
    pub fn covariance(&self) -> Matrix2<f64> {
        let c = &self.covariance_upper;
        Matrix2::new(c[0], c[1], c[1], c[2])
    }

    fn set_covariance(&mut self, p: &Matrix2<f64>) {
        self.covariance_upper = nalgebra::Vector3::new(p[(0, 0)], 0.5 * (p[(0, 1)] + p[(1, 0)]), p[(1, 1)]);
    }

    /// `H x`, the filtered depth.
    pub fn depth(&self) -> f64 {
        self.mean[0]
    }

    /// `d_bar'`, the filtered depth's change per frame.
    pub fn velocity(&self) -> f64 {
        self.mean[1]
    }
}

impl DepthKalman {
    /// A DTM filter with the weights `0.5` and `0.0625`; `q_scale` and `r_scale`
    /// multiply Q_d and R_d (`depth_q_scale`, `depth_r_scale`; docs/method.md §4).
    pub fn new(q_scale: f64, r_scale: f64) -> Self {
        Self { std_weight_position: 10.0 / 20.0, std_weight_velocity: 10.0 / 160.0, q_scale, r_scale }
    }

    /// A new state at a track's first observed depth, with zero velocity and the
    /// initial covariance of docs/method.md §4.
    pub fn initiate(&self, depth: f64) -> DepthState {
        let sp = (2.0 * self.std_weight_position * depth.abs()).max(1e-2);
        let sv = (10.0 * self.std_weight_velocity * depth.abs()).max(1e-5);
        DepthState { mean: Vector2::new(depth, 0.0), covariance_upper: nalgebra::Vector3::new(sp * sp, 0.0, sv * sv) }
    }

    /// Predicts `frames` frames ahead (`frames >= 1`), with the process noise of
    /// that many single steps in closed form, as [`BoxKalman::predict`].
    pub fn predict(&self, state: &mut DepthState, frames: u64) {
        let dt = frames.max(1) as f64;
        let d = state.mean[0].abs();
        let sp = (self.std_weight_position * d).max(1e-2);
        let sv = (self.std_weight_velocity * d).max(1e-5);
        let (qp, qv) = (sp * sp * self.q_scale, sv * sv * self.q_scale);
        let (sum_i, sum_i2) = gap_noise_weights(dt);
        let f = Matrix2::new(1.0, dt, 0.0, 1.0);
        let q = Matrix2::new(dt * qp + sum_i2 * qv, sum_i * qv, sum_i * qv, dt * qv);
        state.mean = f * state.mean;
        let p = f * state.covariance() * f.transpose() + q;
        state.set_covariance(&p);
    }

    /// `P_d + R_d` with R at the predicted depth: the variance of the next
    /// observation about the prediction.
    pub fn innovation_variance(&self, state: &DepthState) -> f64 {
        (state.covariance_upper[0] + self.measurement_variance(state.mean[0])).max(MIN_INNOVATION_VARIANCE)
    }

    fn measurement_variance(&self, depth: f64) -> f64 {
        (self.std_weight_position * depth.abs()).max(1e-2).powi(2) * self.r_scale
    }

    /// Corrects the state with an observed depth; the measurement noise is taken
    /// at that depth.
    pub fn update(&self, state: &mut DepthState, depth: f64) {
        let r = self.measurement_variance(depth);
        let p = state.covariance();
        let s = (p[(0, 0)] + r).max(MIN_INNOVATION_VARIANCE);
        let gain = p.column(0) / s;
        let innovation = depth - state.mean[0];
        state.mean += gain * innovation;
        state.set_covariance(&(p - gain * s * gain.transpose()));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol * (1.0 + a.abs().max(b.abs()))
    }

    #[test]
    fn box_filter_initiate_matches_spec_formula() {
        let kf = BoxKalman::new(std::f64::consts::TAU / 2000.0, 1.0, 1.0);
        let s = kf.initiate(&Vector4::new(0.5, 100.0, 0.4, 80.0));
        let k = std::f64::consts::TAU / 2000.0;
        // [2 sp h k, 2 sp h, 1e-2, 2 sp h, 10 sv h k, 10 sv h, 1e-5, 10 sv h]
        let std = [8.0 * k, 8.0, 1e-2, 8.0, 5.0 * k, 5.0, 1e-5, 5.0];
        for (i, sd) in std.iter().enumerate() {
            assert!(close(s.covariance()[(i, i)], sd * sd, 1e-14), "row {i}");
        }
        assert_eq!(s.mean[0], 0.5);
        assert_eq!(s.mean[4], 0.0);
    }

    #[test]
    fn box_filter_predict_and_update_by_hand() {
        // Planar filter (k = 1), one coordinate worked out by hand.
        let kf = BoxKalman::new(1.0, 1.0, 1.0);
        let mut s = kf.initiate(&Vector4::new(10.0, 20.0, 0.5, 40.0));
        s.mean[4] = 2.0;
        kf.predict(&mut s, 1);
        // x: var 4^2 + 2.5^2 (F P F^T) + 2^2 (Q, sp h = 2), cross 2.5^2, vel 2.5^2 + 0.25^2
        assert!(close(s.mean[0], 12.0, 1e-15));
        assert!(close(s.covariance()[(0, 0)], 16.0 + 6.25 + 4.0, 1e-14));
        assert!(close(s.covariance()[(0, 4)], 6.25, 1e-14));
        assert!(close(s.covariance()[(4, 4)], 6.25 + 0.0625, 1e-14));
        // Update x with z = 14: S = 26.25 + 2^2 (R, sp h = 2)
        let before = s.clone();
        kf.update(&mut s, &Vector4::new(14.0, 20.0, 0.5, 40.0));
        let sxx = 26.25 + 4.0;
        let (gx, gv) = (26.25 / sxx, 6.25 / sxx);
        assert!(close(s.mean[0], 12.0 + gx * 2.0, 1e-13));
        assert!(close(s.mean[4], 2.0 + gv * 2.0, 1e-13));
        assert!(close(s.covariance()[(0, 0)], 26.25 - gx * gx * sxx, 1e-13));
        assert!(close(s.covariance()[(4, 4)], before.covariance()[(4, 4)] - gv * gv * sxx, 1e-13));
        assert!(close(s.covariance()[(0, 4)], 6.25 - gx * gv * sxx, 1e-13));
    }

    #[test]
    fn skipped_frames_accumulate_noise_of_single_steps() {
        // With h' = 0 the height stays put, so k one-frame predictions and one
        // k-frame prediction must agree exactly.
        let kf = BoxKalman::new(0.01, 1.0, 1.0);
        let mut a = kf.initiate(&Vector4::new(1.0, 50.0, 0.3, 60.0));
        a.mean[4] = 0.01;
        a.mean[5] = -1.0;
        let mut b = a.clone();
        for _ in 0..7 {
            kf.predict(&mut a, 1);
        }
        kf.predict(&mut b, 7);
        for i in 0..8 {
            assert!(close(a.mean[i], b.mean[i], 1e-12));
            for j in 0..8 {
                assert!(close(a.covariance()[(i, j)], b.covariance()[(i, j)], 1e-12), "({i},{j})");
            }
        }
    }

    struct DenseState {
        mean: Vector8,
        covariance: Matrix8,
    }

    /// The textbook dense formulas, as ByteTrack writes them.
    fn dense_predict(kf: &BoxKalman, s: &mut DenseState) {
        let h = s.mean[3];
        let (sp, sv, k) = (kf.std_weight_position, kf.std_weight_velocity, kf.horizontal_scale);
        let std = [sp * h * k, sp * h, 1e-2, sp * h, sv * h * k, sv * h, 1e-5, sv * h];
        let mut f = Matrix8::identity();
        for i in 0..4 {
            f[(i, i + 4)] = 1.0;
        }
        let q = Matrix8::from_diagonal(&Vector8::from_fn(|i, _| std[i] * std[i]));
        s.mean = f * s.mean;
        s.covariance = f * s.covariance * f.transpose() + q;
    }

    fn dense_update(kf: &BoxKalman, s: &mut DenseState, z: &Vector4<f64>) {
        let h = s.mean[3];
        let (sp, k) = (kf.std_weight_position, kf.horizontal_scale);
        let r = [sp * h * k, sp * h, 1e-1, sp * h];
        let projected_mean: Vector4<f64> = s.mean.fixed_rows::<4>(0).into_owned();
        let mut projected_cov: Matrix4<f64> = s.covariance.fixed_view::<4, 4>(0, 0).into_owned();
        for i in 0..4 {
            projected_cov[(i, i)] += r[i] * r[i];
        }
        let p_ht: SMatrix<f64, 8, 4> = s.covariance.fixed_view::<8, 4>(0, 0).into_owned();
        let gain: SMatrix<f64, 8, 4> = projected_cov.cholesky().unwrap().solve(&p_ht.transpose()).transpose();
        s.mean += gain * (z - projected_mean);
        s.covariance -= gain * projected_cov * gain.transpose();
    }

    #[test]
    fn structured_filter_equals_dense_formulas() {
        let kf = BoxKalman::new(std::f64::consts::TAU / 3840.0, 1.0, 1.0);
        let mut a = kf.initiate(&Vector4::new(0.3, 200.0, 0.45, 120.0));
        let mut b = DenseState { mean: a.mean, covariance: a.covariance() };
        for step in 0..200 {
            let t = step as f64;
            let z = Vector4::new(
                0.3 + 0.002 * t + (t * 0.7).sin() * 1e-3,
                200.0 + t,
                0.45 + 0.01 * (t * 0.3).cos(),
                120.0 - 0.1 * t,
            );
            kf.predict(&mut a, 1);
            dense_predict(&kf, &mut b);
            if step % 7 != 3 {
                kf.update(&mut a, &z);
                dense_update(&kf, &mut b, &z);
            }
            for i in 0..8 {
                assert!(close(a.mean[i], b.mean[i], 1e-10), "step {step} mean {i}");
                for j in 0..8 {
                    assert!(close(a.covariance()[(i, j)], b.covariance[(i, j)], 1e-10), "step {step} P({i},{j})");
                }
            }
        }
    }

    #[test]
    fn depth_filter_by_hand() {
        let kf = DepthKalman::new(1.0, 1.0);
        let mut s = kf.initiate(4.0);
        // initial std max(2*0.5*4, 1e-2) = 4, max(10*0.0625*4, 1e-5) = 2.5
        assert_eq!(s.covariance(), Matrix2::new(16.0, 0.0, 0.0, 6.25));
        kf.predict(&mut s, 1);
        // Q std at d = 4: 2, 0.25
        assert!(close(s.covariance()[(0, 0)], 16.0 + 6.25 + 4.0, 1e-14));
        assert!(close(s.covariance()[(0, 1)], 6.25, 1e-14));
        assert!(close(s.covariance()[(1, 1)], 6.25 + 0.0625, 1e-14));
        // measurement 5: R std max(0.5*5, 1e-2) = 2.5
        kf.update(&mut s, 5.0);
        let sv = 26.25 + 6.25;
        assert!(close(s.mean[0], 4.0 + 26.25 / sv, 1e-13));
        assert!(close(s.mean[1], 6.25 / sv, 1e-13));
        // a tiny depth uses the floors
        let t = kf.initiate(0.0);
        assert!(close(t.covariance()[(0, 0)], 1e-4, 1e-12) && close(t.covariance()[(1, 1)], 1e-10, 1e-12));
        assert_eq!(t.covariance()[(0, 1)], 0.0);
    }

    #[test]
    fn zero_noise_scales_stay_finite() {
        let kf = DepthKalman::new(0.0, 0.0);
        let mut s = kf.initiate(3.0);
        for step in 0..50 {
            kf.predict(&mut s, 1);
            kf.update(&mut s, 3.0 + (step % 3) as f64);
            assert!(s.mean.iter().chain(s.covariance_upper.iter()).all(|v| v.is_finite()));
        }
        let bk = BoxKalman::new(1.0, 0.0, 0.0);
        let mut b = bk.initiate(&Vector4::new(1.0, 2.0, 0.5, 10.0));
        for _ in 0..20 {
            bk.predict(&mut b, 1);
            bk.update(&mut b, &Vector4::new(1.5, 2.0, 0.5, 10.0));
            assert!(b.mean.iter().chain(b.covariance_blocks.iter()).all(|v| v.is_finite()));
        }
    }
}
