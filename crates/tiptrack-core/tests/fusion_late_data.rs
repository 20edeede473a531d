//! Late data: the patent's claim (the fused result does not depend on the delays as long as the
//! tracks arrive before the fusion time), exact buffer-and-replay in the centralized filter, and
//! the joint-covariance recursion agreeing with the local trackers' own covariances.

mod fusion_common;

use fusion_common::{issue3, ungated, Run, Scenario};
use tiptrack_core::fusion::{CentralizedConfig, CentralizedFilter, FusedTrack, FusionCenter, FusionCenterConfig, Rejection};
use tiptrack_core::local_tracker::LocalTrack;
use tiptrack_core::models::ConstantVelocity;
use tiptrack_core::time::NS_PER_MS;
use tiptrack_core::Nanos;

const WINDOW: Nanos = 150 * NS_PER_MS;

fn center(sc: &Scenario) -> FusionCenter<6> {
    let cfg = FusionCenterConfig { sensors: 3, window_ns: WINDOW, future_tolerance_ns: NS_PER_MS };
    FusionCenter::new(cfg, Box::new(ConstantVelocity::new(sc.q))).unwrap()
}

fn central(sc: &Scenario) -> CentralizedFilter<6> {
    let cfg = CentralizedConfig { sensors: 3, window_ns: WINDOW, future_tolerance_ns: NS_PER_MS, init_derivative_var: [sc.v0_var; 2] };
    CentralizedFilter::new(cfg, Box::new(ConstantVelocity::new(sc.q))).unwrap()
}

/// Local tracks of a run, with their arrival times, in arrival order.
fn tracks(sc: &Scenario, run: &Run) -> Vec<(usize, LocalTrack<6>, Nanos)> {
    let mut tr = sc.trackers();
    // Each sensor's tracker runs at the sensor, in its own time order (arrival is FIFO per sensor).
    run.events.iter().filter_map(|e| Some((e.sensor, ungated(tr[e.sensor].update(e.t_sensor_ns, &e.z, None))?, e.arrival_ns))).collect()
}

/// Fused tracks at every fusion time, each computed once everything that arrived by
/// `t_k + lag` is in.
fn fuse_all(sc: &Scenario, run: &Run, lag: Nanos) -> Vec<Option<FusedTrack<6>>> {
    let tr = tracks(sc, run);
    let mut c = center(sc);
    let mut it = tr.iter().peekable();
    let mut out = Vec::new();
    for &tk in &run.fusion_times {
        while let Some((s, t, a)) = it.next_if(|(_, _, a)| *a <= tk + lag) {
            c.on_track(*s, t, *a).unwrap();
        }
        out.push(c.fuse(tk).ok());
    }
    out
}

#[test]
fn fused_track_does_not_depend_on_delays_once_the_tracks_have_arrived() {
    let sc = issue3();
    for seed in [7, 8, 9] {
        let undelayed = sc.run(seed, false);
        let delayed = sc.run(seed, true);
        // Same measurements; only the arrival times differ.
        let key = |r: &Run| {
            let mut v: Vec<_> = r.events.iter().map(|e| (e.t_ref_ns, e.sensor, e.z)).collect();
            v.sort_by_key(|x| (x.0, x.1));
            v
        };
        assert!(key(&undelayed) == key(&delayed), "the two runs must share their measurements");

        let a: Vec<FusedTrack<6>> = fuse_all(&sc, &undelayed, 0).into_iter().map(|f| f.expect("every sensor starts before 20 ms")).collect();
        // Delays are at most 120 ms: fusing at t_k after everything up to t_k + 121 ms has arrived.
        let b: Vec<FusedTrack<6>> = fuse_all(&sc, &delayed, 121 * NS_PER_MS).into_iter().map(Option::unwrap).collect();
        let (mut dx, mut dp) = (0.0f64, 0.0f64);
        for (fa, fb) in a.iter().zip(&b) {
            assert_eq!(fa.tracks_used, fb.tracks_used);
            dx = dx.max((fa.x - fb.x).abs().max());
            dp = dp.max((fa.p - fb.p).abs().max());
        }
        eprintln!("seed {seed}: max |Δx| = {dx:e}, max |ΔP| = {dp:e} over {} fusion times", a.len());
        assert!(dx <= 1e-9 && dp <= 1e-9);

        // And the test can fail: fusing in real time (only what has arrived by t_k) differs.
        let live = fuse_all(&sc, &delayed, 0);
        let differ = a.iter().zip(&live).filter(|(fa, fl)| fl.as_ref().is_none_or(|fl| (fa.x - fl.x).abs().max() > 1e-6)).count();
        assert!(differ > a.len() / 2, "only {differ} of {} live fusions differ from the undelayed ones", a.len());
    }
}

#[test]
fn centralized_replay_equals_in_order_filtering() {
    let sc = issue3();
    let undelayed = sc.run(11, false);
    let delayed = sc.run(11, true);
    let feed = |run: &Run, lag: Nanos| {
        let mut c = central(&sc);
        let mut it = run.events.iter().peekable();
        let mut out = Vec::new();
        let mut replays = 0;
        for &tk in &run.fusion_times {
            while let Some(e) = it.next_if(|e| e.arrival_ns <= tk + lag) {
                replays += c.on_measurement(e.sensor, e.t_ref_ns, &e.z, &sc.sensors[e.sensor].r, e.arrival_ns).unwrap();
            }
            out.push(c.estimate(tk).unwrap());
        }
        (out, replays, c.reorder_stats())
    };
    let (a, ra, _) = feed(&undelayed, 0);
    let (b, rb, stats) = feed(&delayed, 121 * NS_PER_MS);
    assert_eq!(ra, 0);
    assert!(rb > 100 && stats.late_replayed > 50, "replays {rb}, {stats:?}");
    for (ga, gb) in a.iter().zip(&b) {
        assert!((ga.x - gb.x).abs().max() <= 1e-9 && (ga.p - gb.p).abs().max() <= 1e-9);
    }
}

#[test]
fn joint_recursion_reproduces_each_local_covariance() {
    // The center recomputes every P_ii from K_i, H_i, R_i; it must equal the tracker's own P.
    // (At start-up the shared prior makes it slightly larger, by q·Δt in the velocity variance.)
    let sc = issue3();
    let run = sc.run(12, true);
    let mut c = center(&sc);
    let mut worst_after_1s = 0.0f64;
    for (s, t, a) in tracks(&sc, &run) {
        c.on_track(s, &t, a).unwrap();
        let (sensors, _, cov) = c.joint_at(t.t_ns).unwrap();
        let i = sensors.iter().position(|&x| x == s).unwrap();
        let rel = (cov.block(i, i) - t.p).abs().max() / t.p.abs().max();
        if t.t_ns > 1_000 * NS_PER_MS {
            worst_after_1s = worst_after_1s.max(rel);
        }
        assert!(rel < 5e-3, "sensor {s} at {} ns: relative difference {rel}", t.t_ns);
    }
    eprintln!("worst relative |P_ii − P_local| after 1 s: {worst_after_1s:e}");
    assert!(worst_after_1s < 1e-6);
}

#[test]
fn beyond_the_window_is_rejected_and_counted_never_used() {
    let sc = issue3();
    let run = sc.run(13, false);
    let tr = tracks(&sc, &run);
    let mut c = center(&sc);
    // Sensor 2's stream is held back; sensor 0 and 1 go on for 400 ms.
    let held: Vec<_> = tr.iter().filter(|(s, t, _)| *s == 2 && t.t_ns < 400 * NS_PER_MS).collect();
    for (s, t, a) in tr.iter().filter(|(s, t, _)| *s != 2 && t.t_ns < 400 * NS_PER_MS) {
        c.on_track(*s, t, *a).unwrap();
    }
    let before = c.fuse(400 * NS_PER_MS).unwrap();
    assert_eq!(before.tracks_used, 2);
    let now = c.now_ns().unwrap();
    let mut too_late = 0;
    for (s, t, _) in held.iter().filter(|(_, t, _)| now - t.t_ns > WINDOW) {
        match c.on_track(*s, t, now) {
            Err(Rejection::TooLate { age_ns, window_ns, .. }) => {
                assert!(age_ns > window_ns);
                too_late += 1;
            }
            other => panic!("{other:?}"),
        }
    }
    assert!(too_late > 0);
    assert_eq!(c.rejections().too_late, too_late);
    // What was refused changed nothing.
    assert_eq!(c.fuse(400 * NS_PER_MS).unwrap(), before);
    // The ones still inside the window are used: the first as a fallback re-initialisation (its
    // sensor's earlier tracks, its initialising one too, are gone), inexact until resynchronised.
    let st = c.sensor_status()[2];
    assert_eq!((st.gaps, st.fallbacks), (too_late, 0));
    for (s, t, _) in held.iter().filter(|(_, t, _)| now - t.t_ns <= WINDOW) {
        c.on_track(*s, t, now).unwrap();
    }
    let st = c.sensor_status()[2];
    assert!(!st.exact && st.fallbacks == 1, "{st:?}");
    assert_eq!(c.fuse(400 * NS_PER_MS).unwrap().tracks_used, 3);
}
