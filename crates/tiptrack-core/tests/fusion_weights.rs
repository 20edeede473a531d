//! The three forms of the optimal fusion rule agree (fusion-math.md §1.1): BLUE / generalized
//! Millman, the patent's M_ij, N_i, M_n, and Bar-Shalom–Campo for two tracks; CI and naive fusion.

mod fusion_common;

use fusion_common::Rng;
use nalgebra::DMatrix;
use tiptrack_core::filters::Gaussian;
use tiptrack_core::fusion::{blue, covariance_intersection, independent, BlockCov, BlueSolver, CiCriterion, FusionError, PatentTerms};
use tiptrack_core::{Matrix, Vector};

/// A random joint covariance of m tracks with strong cross-correlation (common part + own parts).
fn random_joint<const N: usize>(rng: &mut Rng, m: usize) -> BlockCov<N> {
    let common = rng.spd::<N>(1.0);
    let own: Vec<Matrix<N, N>> = (0..m).map(|_| rng.spd::<N>(0.5)).collect();
    let mix: Vec<Matrix<N, N>> = (0..m).map(|_| Matrix::<N, N>::identity() + Matrix::<N, N>::from_fn(|_, _| 0.2 * rng.normal())).collect();
    BlockCov::from_fn(m, |i, j| mix[i] * common * mix[j].transpose() + if i == j { own[i] } else { Matrix::<N, N>::zeros() })
}

fn max_abs(d: &DMatrix<f64>) -> f64 {
    d.iter().fold(0.0, |a, &b| a.max(b.abs()))
}

#[test]
fn blue_equals_dense_formula_and_patent_form() {
    let mut rng = Rng::new(1);
    for m in 1..=4 {
        let cov = random_joint::<6>(&mut rng, m);
        let xs: Vec<Vector<6>> = (0..m).map(|_| rng.normal_vec::<6>()).collect();
        let (g, gains) = blue(&xs, &cov).unwrap();

        // Dense: P_f = (e'Σ⁻¹e)⁻¹, [L] = P_f e'Σ⁻¹.
        let sigma = cov.to_dense();
        let e = DMatrix::from_fn(6 * m, 6, |r, c| if r % 6 == c { 1.0 } else { 0.0 });
        let si = sigma.clone().try_inverse().unwrap();
        let pf = (e.transpose() * &si * &e).try_inverse().unwrap();
        let l = &pf * e.transpose() * &si;
        let xstack = DMatrix::from_fn(6 * m, 1, |r, _| xs[r / 6][r % 6]);
        let xf = &l * xstack;
        assert!(max_abs(&(DMatrix::from_column_slice(6, 6, g.p.as_slice()) - &pf)) < 1e-10, "m={m}");
        assert!((0..6).all(|r| (g.x[r] - xf[(r, 0)]).abs() < 1e-10), "m={m}");
        for (i, li) in gains.iter().enumerate() {
            assert!(max_abs(&(DMatrix::from_column_slice(6, 6, li.as_slice()) - l.columns(6 * i, 6))) < 1e-10);
        }
        let sum: Matrix<6, 6> = gains.iter().sum();
        assert!((sum - Matrix::<6, 6>::identity()).abs().max() < 1e-12);

        // Patent form: L = −N'M⁻¹, P_f = M_n − N'M⁻¹N, and its P_f expression at the optimum.
        let pt = PatentTerms::from_cov(&cov).unwrap();
        let (pl, pp) = pt.optimal().unwrap();
        assert!((pp - g.p).abs().max() < 1e-10, "m={m}");
        for (a, b) in pl.iter().zip(&gains) {
            assert!((a - b).abs().max() < 1e-9, "m={m}");
        }
        assert!((pt.fused_covariance(&gains).unwrap() - g.p).abs().max() < 1e-10);
    }
}

#[test]
fn patent_covariance_holds_for_any_gains_summing_to_identity_and_the_blue_is_smallest() {
    let mut rng = Rng::new(2);
    let m = 3;
    let cov = random_joint::<6>(&mut rng, m);
    let pt = PatentTerms::from_cov(&cov).unwrap();
    let (_, p_opt) = pt.optimal().unwrap();
    for _ in 0..20 {
        let mut l: Vec<Matrix<6, 6>> = (0..m - 1).map(|_| Matrix::<6, 6>::from_fn(|_, _| 0.3 * rng.normal())).collect();
        let sum: Matrix<6, 6> = l.iter().sum();
        l.push(Matrix::<6, 6>::identity() - sum);
        // E[e_f e_f'] with e_f = Σ L_i e_i, directly from Σ.
        let mut direct = Matrix::<6, 6>::zeros();
        for i in 0..m {
            for j in 0..m {
                direct += l[i] * cov.block(i, j) * l[j].transpose();
            }
        }
        let patent = pt.fused_covariance(&l).unwrap();
        assert!((patent - direct).abs().max() < 1e-10 * direct.abs().max());
        // The optimum is smallest in the PSD order: P(L) − P_opt has no negative eigenvalue.
        let gap = (patent - p_opt).symmetric_eigen().eigenvalues.min();
        assert!(gap > -1e-9, "smallest eigenvalue of P(L) − P_opt = {gap}");
    }
}

#[test]
fn two_tracks_match_bar_shalom_campo() {
    let mut rng = Rng::new(3);
    let cov = random_joint::<6>(&mut rng, 2);
    let (x1, x2) = (rng.normal_vec::<6>(), rng.normal_vec::<6>());
    let (p11, p22, p12) = (cov.block(0, 0), cov.block(1, 1), cov.block(0, 1));
    let u = p11 + p22 - p12 - p12.transpose();
    let ui = u.try_inverse().unwrap();
    let x_bc = x1 + (p11 - p12) * ui * (x2 - x1);
    let p_bc = p11 - (p11 - p12) * ui * (p11 - p12.transpose());
    let (g, _) = blue(&[x1, x2], &cov).unwrap();
    assert!((g.x - x_bc).abs().max() < 1e-10);
    assert!((g.p - p_bc).abs().max() < 1e-10);
}

#[test]
fn independent_is_blue_without_cross_covariance_and_solver_reuse_is_exact() {
    let mut rng = Rng::new(4);
    let ps: Vec<Matrix<6, 6>> = (0..3).map(|_| rng.spd::<6>(1.0)).collect();
    let xs: Vec<Vector<6>> = (0..3).map(|_| rng.normal_vec::<6>()).collect();
    let diag = BlockCov::from_fn(3, |i, j| if i == j { ps[i] } else { Matrix::<6, 6>::zeros() });
    let (g, _) = blue(&xs, &diag).unwrap();
    let tracks: Vec<Gaussian<6>> = (0..3).map(|i| Gaussian { x: xs[i], p: ps[i] }).collect();
    let n = independent(&tracks).unwrap();
    assert!((g.x - n.x).abs().max() < 1e-10 && (g.p - n.p).abs().max() < 1e-10);

    // The reused work space gives the same numbers as a fresh solve, across sizes.
    let mut s = BlueSolver::<6>::new();
    let full = random_joint::<6>(&mut rng, 3);
    let a = s.fuse(3, |i, j| full.block(i, j), |i| xs[i]).unwrap();
    let _ = s.fuse(2, |i, j| full.block(i, j), |i| xs[i]).unwrap();
    let b = s.fuse(3, |i, j| full.block(i, j), |i| xs[i]).unwrap();
    assert_eq!(a, b);
}

#[test]
fn bad_joint_covariances_are_specific_errors() {
    let mut rng = Rng::new(5);
    let cov = random_joint::<2>(&mut rng, 2);
    let xs = [Vector::<2>::zeros(), Vector::<2>::zeros()];
    // The same track twice (Σ singular but PSD): the limit is that track, found with the loading.
    let p = rng.spd::<2>(1.0);
    let singular = BlockCov::from_fn(2, |_, _| p);
    let x = Vector::<2>::new(1.0, -2.0);
    let mut s = BlueSolver::<2>::new();
    let g = s.fuse(2, |i, j| singular.block(i, j), |_| x).unwrap();
    assert!(s.regularised());
    assert!((g.p - p).abs().max() < 1e-6 * p.abs().max() && (g.x - x).abs().max() < 1e-9, "{g:?}");
    // A block with a negative eigenvalue well beyond the loading is an error.
    let bad = BlockCov::from_fn(2, |i, j| if i == j { p } else { p * 1.5 });
    assert_eq!(blue(&xs, &bad).unwrap_err(), FusionError::NotPositiveDefinite { what: "joint covariance of the local tracks" });
    let mut d = cov.to_dense();
    d[(0, 0)] = -1.0;
    assert!(matches!(blue(&xs, &BlockCov::from_dense(&d).unwrap()), Err(FusionError::NotPositiveDefinite { .. })));
    assert_eq!(blue(&xs[..1], &cov).unwrap_err(), FusionError::DimensionMismatch { what: "tracks vs joint covariance", expected: 2, got: 1 });
    assert!(matches!(BlockCov::<2>::new(2, vec![p; 3]), Err(FusionError::DimensionMismatch { expected: 4, got: 3, .. })));
}

#[test]
fn ci_weights_minimise_the_criterion_and_ci_is_never_overconfident_for_a_copy() {
    let mut rng = Rng::new(6);
    let a = Gaussian { x: Vector::<2>::new(0.0, 0.0), p: Matrix::<2, 2>::new(4.0, 0.0, 0.0, 0.25) };
    let b = Gaussian { x: Vector::<2>::new(1.0, 1.0), p: Matrix::<2, 2>::new(0.25, 0.0, 0.0, 4.0) };
    for crit in [CiCriterion::Trace, CiCriterion::Determinant] {
        let ci = covariance_intersection(&[a, b], crit).unwrap();
        let f = |p: &Matrix<2, 2>| if crit == CiCriterion::Trace { p.trace() } else { p.determinant() };
        // By symmetry ω = ½ for both criteria.
        assert!((ci.omega[0] - 0.5).abs() < 1e-6, "{crit:?}: ω = {:?}", ci.omega);
        // No ω on a fine grid does better.
        for k in 0..=1000 {
            let w = k as f64 / 1000.0;
            let i = a.p.try_inverse().unwrap() * w + b.p.try_inverse().unwrap() * (1.0 - w);
            assert!(f(&ci.fused.p) <= f(&i.try_inverse().unwrap()) * (1.0 + 1e-9));
        }
    }
    // Three random tracks: the optimum beats every grid point of the simplex.
    let ts: Vec<Gaussian<3>> = (0..3).map(|_| Gaussian { x: rng.normal_vec::<3>(), p: rng.spd::<3>(1.0) }).collect();
    let ci = covariance_intersection(&ts, CiCriterion::Determinant).unwrap();
    assert!((ci.omega.iter().sum::<f64>() - 1.0).abs() < 1e-12 && ci.omega.iter().all(|&w| w >= 0.0));
    let inv: Vec<Matrix<3, 3>> = ts.iter().map(|t| t.p.try_inverse().unwrap()).collect();
    for i in 0..=50 {
        for j in 0..=(50 - i) {
            let (w0, w1) = (i as f64 / 50.0, j as f64 / 50.0);
            let info = inv[0] * w0 + inv[1] * w1 + inv[2] * (1.0 - w0 - w1);
            assert!(ci.fused.p.determinant() <= 1.0 / info.determinant() * (1.0 + 1e-9));
        }
    }
    // The same track twice (fully correlated): CI returns it unchanged, naive fusion halves P.
    let ci = covariance_intersection(&[a, a], CiCriterion::Trace).unwrap();
    assert!((ci.fused.p - a.p).abs().max() < 1e-9 && (ci.fused.x - a.x).abs().max() < 1e-9);
    assert!((independent(&[a, a]).unwrap().p - a.p * 0.5).abs().max() < 1e-12);
}

#[test]
fn ci_chooses_omega_on_the_position_block_unless_asked_for_the_whole_state() {
    // Two 6-state tracks [position (mm); velocity (mm/s)]: A is the better in position, B has a
    // velocity variance 10⁴ times smaller. A whole-state trace lets the (mm/s)² choose ω.
    let diag = |p: f64, v: f64| Matrix::<6, 6>::from_diagonal(&Vector::<6>::new(p, p, p, v, v, v));
    let a = Gaussian { x: Vector::<6>::zeros(), p: diag(0.05, 400.0) };
    let b = Gaussian { x: Vector::<6>::repeat(0.1), p: diag(0.5, 0.04) };
    let pos_trace = |p: &Matrix<6, 6>| p.fixed_view::<3, 3>(0, 0).trace();
    let pos_det = |p: &Matrix<6, 6>| p.fixed_view::<3, 3>(0, 0).determinant();
    let on = |w: f64| (a.p.try_inverse().unwrap() * w + b.p.try_inverse().unwrap() * (1.0 - w)).try_inverse().unwrap();
    for (crit, f) in [(CiCriterion::Trace, &pos_trace as &dyn Fn(&Matrix<6, 6>) -> f64), (CiCriterion::Determinant, &pos_det)] {
        let ci = covariance_intersection(&[a, b], crit).unwrap();
        // The minimum of the position criterion over a fine grid of ω.
        for k in 0..=2000 {
            let w = k as f64 / 2000.0;
            assert!(f(&ci.fused.p) <= f(&on(w)) * (1.0 + 1e-9), "{crit:?} at ω = {w}: {} > {}", f(&ci.fused.p), f(&on(w)));
        }
        // Diagonal blocks: the position block alone decides, and A is the better there.
        assert!(ci.omega[0] > 0.9, "{crit:?}: ω = {:?}", ci.omega);
    }
    let full = covariance_intersection(&[a, b], CiCriterion::FullTrace).unwrap();
    let pos = covariance_intersection(&[a, b], CiCriterion::Trace).unwrap();
    eprintln!("ω on the position block {:?}, on the whole state {:?}", pos.omega, full.omega);
    // The whole-state trace trades A's position for B's velocity (ω ≈ ½): its position
    // variance is 1.8× the position criterion's.
    assert!(full.omega[0] < 0.6, "the whole-state trace follows the velocity: ω = {:?}", full.omega);
    assert!(pos_trace(&pos.fused.p) < 0.6 * pos_trace(&full.fused.p));
    for k in 0..=200 {
        let w = k as f64 / 200.0;
        assert!(full.fused.p.trace() <= on(w).trace() * (1.0 + 1e-9));
        let fd = covariance_intersection(&[a, b], CiCriterion::FullDeterminant).unwrap();
        assert!(fd.fused.p.determinant() <= on(w).determinant() * (1.0 + 1e-9));
    }
}
