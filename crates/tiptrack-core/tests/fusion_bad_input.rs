//! Bad input reaching the fusion center or the centralized filter: each is a specific rejection,
//! counted by reason, and the fusion goes on exactly as if it had never arrived. Also the
//! pipeline entry point that benchmarks call.

mod fusion_common;

use fusion_common::{issue3, ungated};
use tiptrack_core::fusion::{
    run_events, CentralizedConfig, CentralizedFilter, FusionCenter, FusionCenterConfig, FusionError, Method, Pipeline, Rejection, SensorEvent,
};
use tiptrack_core::local_tracker::LocalTrack;
use tiptrack_core::models::ConstantVelocity;
use tiptrack_core::time::NS_PER_MS;
use tiptrack_core::{FilterError, Matrix, Nanos, Vector};

fn center(window_ns: Nanos) -> FusionCenter<6> {
    let cfg = FusionCenterConfig { sensors: 3, window_ns, future_tolerance_ns: NS_PER_MS };
    FusionCenter::new(cfg, Box::new(ConstantVelocity::new(200.0))).unwrap()
}

#[test]
fn each_bad_track_is_a_specific_counted_rejection_and_changes_nothing() {
    let sc = issue3();
    let run = sc.run(21, true);
    let mut tr = sc.trackers();
    let tracks: Vec<(usize, LocalTrack<6>, Nanos)> =
        run.events.iter().take(60).filter_map(|e| Some((e.sensor, ungated(tr[e.sensor].update(e.t_sensor_ns, &e.z, None))?, e.arrival_ns))).collect();
    let mut clean = center(150 * NS_PER_MS);
    let mut dirty = center(150 * NS_PER_MS);
    let (mut seen_update, mut n_bad) = (None, 0u64);
    for (i, (s, t, a)) in tracks.iter().enumerate() {
        clean.on_track(*s, t, *a).unwrap();
        dirty.on_track(*s, t, *a).unwrap();
        if t.update.is_some() && seen_update.is_none() {
            seen_update = Some((*s, t.clone(), *a));
        }
        if i != 40 {
            continue;
        }
        // Now throw everything bad at `dirty`.
        let mut bad = t.clone();
        bad.t_ns += 1;
        let mut npd = bad.clone();
        npd.p[(0, 0)] = -1.0;
        let e = dirty.on_track(*s, &npd, *a).unwrap_err();
        assert!(matches!(e, Rejection::BadInput { source: FilterError::NotPositiveDefinite { what: "track covariance P" }, .. }), "{e}");
        let mut asym = bad.clone();
        asym.p[(0, 1)] += 1.0;
        assert!(matches!(dirty.on_track(*s, &asym, *a), Err(Rejection::BadInput { source: FilterError::NotSymmetric { .. }, .. })));
        let mut nan = bad.clone();
        nan.x[4] = f64::NAN;
        assert!(matches!(dirty.on_track(*s, &nan, *a), Err(Rejection::BadInput { source: FilterError::NonFinite { index: 4, .. }, .. })));
        let e = dirty.on_track(7, &bad, *a).unwrap_err();
        assert_eq!(e, Rejection::UnknownSensor { sensor: 7, sensors: 3 });
        assert!(e.to_string().contains('7') && e.to_string().contains('3'));
        let mut future = bad.clone();
        future.t_ns = *a + 10 * NS_PER_MS;
        assert!(matches!(dirty.on_track(*s, &future, *a), Err(Rejection::FromTheFuture { tolerance_ns: NS_PER_MS, .. })));
        assert_eq!(dirty.on_track(*s, t, *a).unwrap_err(), Rejection::Duplicate { sensor: *s, t_ns: t.t_ns });
        let mut older = t.clone();
        older.t_ns -= 1;
        assert!(matches!(dirty.on_track(*s, &older, *a), Err(Rejection::OutOfOrderWithinSensor { .. })));
        n_bad = 7;
    }
    assert_eq!(n_bad, 7, "the bad inputs were sent");
    let r = dirty.rejections();
    assert_eq!((r.bad_input, r.unknown_sensor, r.from_the_future, r.duplicate, r.out_of_order_within_sensor), (3, 1, 1, 1, 1));
    assert_eq!(r.total(), n_bad);
    assert_eq!(clean.rejections().total(), 0);
    // Fusion goes on, identical to the center that never saw the bad inputs.
    let t_end = tracks.last().unwrap().1.t_ns;
    for method in [Method::Optimal, Method::Independent] {
        assert_eq!(dirty.fuse_with(t_end, method).unwrap(), clean.fuse_with(t_end, method).unwrap());
    }

    // An update from a sensor whose initialising track has not been seen waits for it (its
    // sequence number says that earlier tracks exist): not used, no known cross-covariance.
    let (s, upd, a) = seen_update.unwrap();
    assert!(upd.seq > 0);
    let mut fresh = center(150 * NS_PER_MS);
    assert_eq!(fresh.on_track(s, &upd, a).unwrap(), tiptrack_core::fusion::Accepted { replayed: 0, held: true });
    assert_eq!(fresh.fuse(upd.t_ns).unwrap_err(), FusionError::NoTracks { t_ns: upd.t_ns });
    assert_eq!(fresh.sensor_status()[s].held, 1);
    // When they can no longer arrive in time (the window has passed), it re-initialises the
    // sensor from its own P, as a fallback: counted, inexact until resynchronised.
    let other = (s + 1) % 3;
    let mut late = tracks.iter().find(|(si, t, _)| *si == other && t.update.is_none()).unwrap().1.clone();
    late.t_ns = upd.t_ns + 200 * NS_PER_MS;
    fresh.on_track(other, &late, late.t_ns).unwrap();
    let st = fresh.sensor_status()[s];
    assert!(!st.exact && st.held == 0 && st.gaps == upd.seq && st.fallbacks == 1, "{st:?}");
    let f = fresh.fuse(late.t_ns).unwrap();
    assert_eq!(f.tracks_used, 2);
    assert_eq!(fresh.rejections().total(), 0);
}

#[test]
fn fusion_requests_outside_what_is_held_are_errors() {
    let sc = issue3();
    let run = sc.run(22, false);
    let mut tr = sc.trackers();
    let mut c = center(50 * NS_PER_MS);
    assert!(FusionCenter::<6>::new(FusionCenterConfig { sensors: 0, window_ns: 0, future_tolerance_ns: 0 }, Box::new(ConstantVelocity::new(1.0))).is_err());
    assert_eq!(c.fuse(0).unwrap_err(), FusionError::NoTracks { t_ns: 0 });
    for e in run.events.iter().filter(|e| e.t_ref_ns < 500 * NS_PER_MS) {
        if let Some(t) = ungated(tr[e.sensor].update(e.t_sensor_ns, &e.z, None)) {
            c.on_track(e.sensor, &t, e.arrival_ns).unwrap();
        }
    }
    assert!(matches!(c.fuse(100 * NS_PER_MS), Err(FusionError::TooOld { t_ns, oldest_ns }) if t_ns == 100 * NS_PER_MS && oldest_ns > t_ns));
    assert!(c.fuse(480 * NS_PER_MS).is_ok());
    assert!(c.reorder_stats().committed > 0);
}

#[test]
fn centralized_refuses_bad_measurements_by_reason() {
    let cfg = CentralizedConfig { sensors: 2, window_ns: 100 * NS_PER_MS, future_tolerance_ns: 0, init_derivative_var: [2500.0; 2] };
    let mut c = CentralizedFilter::<6>::new(cfg, Box::new(ConstantVelocity::new(200.0))).unwrap();
    let r = Matrix::<3, 3>::identity() * 0.1;
    let z = Vector::<3>::new(1.0, 2.0, 3.0);
    c.on_measurement(0, 10 * NS_PER_MS, &z, &r, 20 * NS_PER_MS).unwrap();
    assert_eq!(c.on_measurement(0, 10 * NS_PER_MS, &z, &r, 21 * NS_PER_MS).unwrap_err(), Rejection::Duplicate { sensor: 0, t_ns: 10 * NS_PER_MS });
    assert!(matches!(c.on_measurement(5, 11 * NS_PER_MS, &z, &r, 21 * NS_PER_MS), Err(Rejection::UnknownSensor { sensor: 5, sensors: 2 })));
    assert!(matches!(c.on_measurement(1, 11 * NS_PER_MS, &z, &(r * -1.0), 21 * NS_PER_MS), Err(Rejection::BadInput { .. })));
    assert!(matches!(c.on_measurement(1, 30 * NS_PER_MS, &z, &r, 21 * NS_PER_MS), Err(Rejection::FromTheFuture { .. })));
    c.on_measurement(1, 300 * NS_PER_MS, &z, &r, 310 * NS_PER_MS).unwrap();
    assert!(matches!(c.on_measurement(1, 150 * NS_PER_MS, &z, &r, 311 * NS_PER_MS), Err(Rejection::TooLate { age_ns, window_ns, .. }) if age_ns == 161 * NS_PER_MS && window_ns == 100 * NS_PER_MS));
    // Within-sensor reordering is fine for raw measurements.
    assert_eq!(c.on_measurement(1, 250 * NS_PER_MS, &z, &r, 312 * NS_PER_MS).unwrap(), 1);
    let rj = c.rejections();
    assert_eq!((rj.duplicate, rj.unknown_sensor, rj.bad_input, rj.from_the_future, rj.too_late, rj.total()), (1, 1, 1, 1, 1, 5));
    assert!(c.estimate(400 * NS_PER_MS).is_ok());
}

#[test]
fn pipeline_runs_an_event_stream_through_trackers_center_and_centralized() {
    let sc = issue3();
    let run = sc.run(23, true);
    let events: Vec<SensorEvent> =
        run.events.iter().map(|e| SensorEvent { sensor: e.sensor, t_sensor_ns: e.t_sensor_ns, z: e.z, r: None, arrival_ns: e.arrival_ns }).collect();
    let window = 150 * NS_PER_MS;
    let center = FusionCenter::new(FusionCenterConfig { sensors: 3, window_ns: window, future_tolerance_ns: NS_PER_MS }, Box::new(ConstantVelocity::new(sc.q))).unwrap();
    let ccfg = CentralizedConfig { sensors: 3, window_ns: window, future_tolerance_ns: NS_PER_MS, init_derivative_var: [sc.v0_var; 2] };
    let central = CentralizedFilter::new(ccfg, Box::new(ConstantVelocity::new(sc.q))).unwrap();
    let mut p = Pipeline::new(sc.trackers(), center, Some(central));
    let mut fused = Vec::new();
    let n = run_events(&mut p, &events, sc.fusion_period_ns, Method::Optimal, |f| fused.push(f.clone()));
    assert_eq!(n, events.len());
    assert_eq!((p.tracker_errors, p.unknown_sensor, p.center.rejections().total()), (0, 0, 0));
    // One fused track per period from the first one with a track, at the period's times, in order.
    assert!(fused.len() >= 190, "{} fused tracks", fused.len());
    assert!(fused.windows(2).all(|w| w[1].t_ns - w[0].t_ns == sc.fusion_period_ns));
    let last = fused.last().unwrap();
    let c = p.centralized.as_ref().unwrap().estimate(last.t_ns).unwrap();
    assert!((last.x - c.x).fixed_rows::<3>(0).norm() < 5.0, "fused and centralized agree to within a few mm");
}
