//! Property: covariances stay symmetric positive definite over long runs with random irregular
//! intervals (0, sub-microsecond, up to seconds) and random measurement noise, for every filter.

use proptest::prelude::*;
use tiptrack_core::filters::{Imm, KalmanFilter, ModeTransition, SigmaPoints, UnscentedKalmanFilter};
use tiptrack_core::models::{ConstantAcceleration, ConstantVelocity, MotionModel, Position, Singer};
use tiptrack_core::{Matrix, Vector};

fn spd<const N: usize>(p: &Matrix<N, N>) -> bool {
    let sym = (p - p.transpose()).abs().max() <= 1e-12 * p.abs().max().max(1.0);
    sym && nalgebra::Cholesky::new(*p).is_some()
}

fn dt() -> impl Strategy<Value = i64> {
    prop_oneof![Just(0i64), 1i64..1_000, 1_000i64..50_000_000, 50_000_000i64..2_000_000_000]
}

fn step() -> impl Strategy<Value = (i64, [f64; 3])> {
    (dt(), prop::array::uniform3(-500.0f64..500.0))
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    #[test]
    fn kf_cv(steps in prop::collection::vec(step(), 50..400), r_var in 1e-4f64..1e2, q in 1e-3f64..1e5) {
        let m = ConstantVelocity::new(q);
        let r = Matrix::<3, 3>::identity() * r_var;
        let mut kf = KalmanFilter::new(Vector::<6>::zeros(), Matrix::<6, 6>::identity() * 100.0);
        for (dt, z) in steps {
            kf.predict_model(&m, dt);
            kf.update_position(&Vector::<3>::from(z), &r).unwrap();
            prop_assert!(spd(&kf.p), "P = {}", kf.p);
        }
    }

    #[test]
    fn kf_ca_and_singer(steps in prop::collection::vec(step(), 50..200), singer in any::<bool>()) {
        let m: Box<dyn MotionModel<9>> = if singer { Box::new(Singer::new(2.0, 500.0)) } else { Box::new(ConstantAcceleration::new(1e5)) };
        let r = Matrix::<3, 3>::identity() * 0.5;
        let mut kf = KalmanFilter::new(Vector::<9>::zeros(), Matrix::<9, 9>::identity() * 100.0);
        for (dt, z) in steps {
            kf.predict_model(m.as_ref(), dt);
            kf.update(&Vector::<3>::from(z), &Position::matrix::<9>(), &r).unwrap();
            prop_assert!(spd(&kf.p));
        }
    }

    #[test]
    fn ukf_and_imm(steps in prop::collection::vec(step(), 30..150)) {
        let m = ConstantVelocity::new(100.0);
        let r = Matrix::<3, 3>::identity();
        let mut ukf = UnscentedKalmanFilter::new(Vector::<6>::zeros(), Matrix::<6, 6>::identity() * 10.0, SigmaPoints::default()).unwrap();
        let models: Vec<Box<dyn MotionModel<6>>> = vec![Box::new(m), Box::new(ConstantVelocity::new(1e4))];
        let mut imm = Imm::new(Vector::<6>::zeros(), Matrix::<6, 6>::identity() * 10.0, models, vec![0.5, 0.5],
            ModeTransition::from_sojourn_times(&[1.0, 0.2]).unwrap()).unwrap();
        for (dt, z) in steps {
            let z = Vector::<3>::from(z);
            ukf.predict_model(&m, dt).unwrap();
            ukf.update(&z, &Position, &r).unwrap();
            imm.predict(dt).unwrap();
            imm.update(&z, &Position::matrix::<6>(), &r).unwrap();
            prop_assert!(spd(&ukf.p) && spd(&imm.estimate().p));
            prop_assert!((imm.mu.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        }
    }
}
