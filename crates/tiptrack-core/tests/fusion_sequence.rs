//! Exactness when a sensor's tracks arrive out of order, or never (issue 10, item 4): local
//! tracks carry a per-sensor sequence number; the fusion center places in-window reordering
//! exactly and, on a real gap, counts it and falls back (re-initialises the sensor, fuses it by
//! covariance intersection until its cross-covariances are exact again). Checked against the
//! undelayed fusion and the centralized filter over every raw measurement.

mod fusion_common;

use fusion_common::{issue3, ungated, Rng, Run, Scenario};
use tiptrack_core::fusion::{CentralizedConfig, CentralizedFilter, FusedTrack, FusionCenter, FusionCenterConfig, Rejection};
use tiptrack_core::local_tracker::LocalTrack;
use tiptrack_core::models::ConstantVelocity;
use tiptrack_core::stats::{average_chi2_band, batch_nees_test, nees};
use tiptrack_core::time::NS_PER_MS;
use tiptrack_core::{Matrix, Nanos, Vector};

const WINDOW: Nanos = 150 * NS_PER_MS;
const WARMUP_NS: Nanos = 1_000 * NS_PER_MS;

fn center(sc: &Scenario, sensors: usize) -> FusionCenter<6> {
    let cfg = FusionCenterConfig { sensors, window_ns: WINDOW, future_tolerance_ns: NS_PER_MS };
    FusionCenter::new(cfg, Box::new(ConstantVelocity::new(sc.q))).unwrap()
}

fn central(sc: &Scenario, sensors: usize) -> CentralizedFilter<6> {
    let cfg = CentralizedConfig { sensors, window_ns: WINDOW, future_tolerance_ns: NS_PER_MS, init_derivative_var: [sc.v0_var; 2] };
    CentralizedFilter::new(cfg, Box::new(ConstantVelocity::new(sc.q))).unwrap()
}

/// A run's local tracks (each tracker in its sensor's time order), with the raw measurement, and
/// arrival times: the run's own (`None`), or t + a delay uniform in 5–120 ms drawn per track, NOT
/// first-in-first-out per sensor (`Some(seed)`): a sensor's tracks then overtake each other.
struct Arrival {
    sensor: usize,
    track: LocalTrack<6>,
    z: Vector<3>,
    arrival_ns: Nanos,
}

fn arrivals(sc: &Scenario, run: &Run, shuffle: Option<u64>) -> Vec<Arrival> {
    let mut tr = sc.trackers();
    let mut rng = shuffle.map(Rng::new);
    let mut v: Vec<Arrival> = run
        .events
        .iter()
        .filter_map(|e| {
            let track = ungated(tr[e.sensor].update(e.t_sensor_ns, &e.z, None))?;
            let arrival_ns = match rng.as_mut() {
                Some(r) => track.t_ns + ((5.0 + 115.0 * r.uniform()) * NS_PER_MS as f64) as Nanos,
                None => e.arrival_ns,
            };
            Some(Arrival { sensor: e.sensor, track, z: e.z, arrival_ns })
        })
        .collect();
    v.sort_by_key(|a| (a.arrival_ns, a.sensor, a.track.t_ns));
    v
}

/// Fuses at every fusion time after everything that arrived by t_k + lag is in; also returns
/// the center (for its status).
fn fuse_all(sc: &Scenario, sensors: usize, run: &Run, arr: &[Arrival], lag: Nanos) -> (Vec<Option<FusedTrack<6>>>, FusionCenter<6>) {
    let mut c = center(sc, sensors);
    let mut it = arr.iter().peekable();
    let mut out = Vec::new();
    for &tk in &run.fusion_times {
        while let Some(a) = it.next_if(|a| a.arrival_ns <= tk + lag) {
            c.on_track(a.sensor, &a.track, a.arrival_ns).unwrap();
        }
        out.push(c.fuse(tk).ok());
    }
    (out, c)
}

#[test]
fn tracks_of_a_sensor_arriving_out_of_order_are_placed_exactly() {
    let sc = issue3();
    for seed in [41, 42, 43] {
        let run = sc.run(seed, false);
        let in_order = arrivals(&sc, &run, None);
        let shuffled = arrivals(&sc, &run, Some(seed));
        // Within-sensor overtaking does happen.
        let overtaken = (0..3)
            .map(|s| {
                let ts: Vec<Nanos> = shuffled.iter().filter(|a| a.sensor == s).map(|a| a.track.t_ns).collect();
                ts.windows(2).filter(|w| w[1] < w[0]).count()
            })
            .sum::<usize>();
        assert!(overtaken > 50, "only {overtaken} overtakings");
        let (a, _) = fuse_all(&sc, 3, &run, &in_order, 0);
        let (b, cb) = fuse_all(&sc, 3, &run, &shuffled, 121 * NS_PER_MS);
        let (mut dx, mut dp) = (0.0f64, 0.0f64);
        for (fa, fb) in a.iter().zip(&b) {
            let (fa, fb) = (fa.as_ref().unwrap(), fb.as_ref().unwrap());
            assert_eq!(fa.tracks_used, fb.tracks_used);
            dx = dx.max((fa.x - fb.x).abs().max());
            dp = dp.max((fa.p - fb.p).abs().max());
        }
        eprintln!("seed {seed}: {overtaken} overtakings; max |Δx| = {dx:e}, max |ΔP| = {dp:e}");
        assert!(dx <= 1e-9 && dp <= 1e-9);
        let st = cb.sensor_status();
        assert!(st.iter().all(|s| s.exact && s.gaps == 0 && s.fallbacks == 0 && s.held == 0), "{st:?}");
        assert!(st.iter().map(|s| s.reordered).sum::<u64>() >= overtaken as u64);
        assert_eq!(cb.rejections().total(), 0);

        // Live (only what has arrived by t_k): never the same as in order, but exact over what it
        // holds: a held track is not used before the one ahead of it comes.
        let (live, cl) = fuse_all(&sc, 3, &run, &shuffled, 0);
        assert!(live.iter().flatten().count() > a.len() / 2);
        assert!(cl.sensor_status().iter().all(|s| s.exact && s.gaps == 0));
    }
}

#[test]
fn one_sensor_fused_equals_the_centralized_filter_with_reordered_tracks() {
    // With one sensor the exact fusion is its track, which is the centralized KF over the same
    // measurements: equal to rounding, also when the tracks overtake each other.
    let mut sc = issue3();
    sc.sensors.truncate(1);
    let run = sc.run(44, false);
    let arr = arrivals(&sc, &run, Some(44));
    let mut c = center(&sc, 1);
    let mut k = central(&sc, 1);
    let mut it = arr.iter().peekable();
    let (mut worst, mut n) = (0.0f64, 0);
    for &tk in &run.fusion_times {
        while let Some(a) = it.next_if(|a| a.arrival_ns <= tk + 121 * NS_PER_MS) {
            c.on_track(a.sensor, &a.track, a.arrival_ns).unwrap();
            k.on_measurement(a.sensor, a.track.t_ns, &a.z, &sc.sensors[0].r, a.arrival_ns).unwrap();
        }
        let (Ok(f), Ok(g)) = (c.fuse(tk), k.estimate(tk)) else { continue };
        worst = worst.max((f.x - g.x).abs().max() / (1.0 + g.x.abs().max())).max((f.p - g.p).abs().max() / g.p.abs().max());
        n += 1;
    }
    eprintln!("one sensor: worst relative |fused − centralized| = {worst:e} over {n} fusion times");
    assert!(n > 190 && worst <= 1e-9);
    assert!(c.sensor_status()[0].reordered > 20);
}

/// Drops each track (never arrives) with probability `p_drop`; `hide`: renumber the sequence
/// numbers so that the center cannot see the gaps (the old, silently inexact behaviour).
fn dropped(arr: Vec<Arrival>, seed: u64, p_drop: f64, hide: bool) -> (Vec<Arrival>, usize) {
    let mut rng = Rng::new(seed ^ 0xD80B);
    let mut kept: Vec<Arrival> = arr.into_iter().filter(|a| a.track.seq == 0 || rng.uniform() >= p_drop).collect();
    let n_dropped_max = kept.len();
    if hide {
        for s in 0..3 {
            let mut by_seq: Vec<&mut Arrival> = kept.iter_mut().filter(|a| a.sensor == s).collect();
            by_seq.sort_by_key(|a| a.track.seq);
            for (i, a) in by_seq.into_iter().enumerate() {
                a.track.seq = i as u64;
            }
        }
    }
    (kept, n_dropped_max)
}

#[test]
fn a_dropped_track_is_counted_and_the_fallback_is_honest() {
    let sc = issue3();
    let run = sc.run(45, false);
    let all = arrivals(&sc, &run, Some(45));
    let total = all.len();
    let (kept, _) = dropped(all, 45, 0.05, false);
    let lost = total - kept.len();
    let mut c = center(&sc, 3);
    let mut k = central(&sc, 3);
    // The centralized filter sees every measurement (the dropped tracks' ones too): the local
    // tracks carry them all, so its covariance is the floor for any honest fusion of them.
    let mut allm: Vec<(usize, Nanos, Vector<3>, Nanos)> = arrivals(&sc, &run, Some(45)).iter().map(|a| (a.sensor, a.track.t_ns, a.z, a.arrival_ns)).collect();
    allm.sort_by_key(|m| m.3);
    let (mut it, mut im) = (kept.iter().peekable(), allm.iter().peekable());
    let (mut worst, mut inexact_seen, mut n) = (f64::INFINITY, 0, 0);
    for &tk in &run.fusion_times {
        while let Some(a) = it.next_if(|a| a.arrival_ns <= tk) {
            c.on_track(a.sensor, &a.track, a.arrival_ns).unwrap();
        }
        while let Some(m) = im.next_if(|m| m.3 <= tk) {
            k.on_measurement(m.0, m.1, &m.2, &sc.sensors[m.0].r, m.3).unwrap();
        }
        if tk < WARMUP_NS {
            continue;
        }
        let (f, g) = (c.fuse(tk).unwrap(), k.estimate(tk).unwrap());
        // P_fused − P_centralized ⪰ 0: smallest eigenvalue relative to the centralized's scale.
        let d = (f.p - g.p).symmetric_eigenvalues().min() / g.p.symmetric_eigenvalues().max();
        worst = worst.min(d);
        inexact_seen += usize::from(c.sensor_status().iter().any(|s| !s.exact));
        n += 1;
    }
    let st = c.sensor_status();
    let gaps: u64 = st.iter().map(|s| s.gaps).sum();
    eprintln!("{lost} of {total} tracks dropped: {st:?}; inexact at {inexact_seen} of {n} fusion times; min eig(P_f − P_c)/|P_c| = {worst:e}");
    // Every drop is a gap (a drop among the last tracks of a sensor may still be pending).
    assert!(gaps as usize <= lost && gaps as usize + 3 >= lost, "{gaps} gaps for {lost} drops");
    assert_eq!(st.iter().map(|s| s.fallbacks).sum::<u64>(), gaps);
    // (With a gap every ~20 tracks of a sensor, some sensor is nearly always resynchronising.)
    assert!(inexact_seen > 0);
    assert!(worst >= -1e-9, "the fused covariance is below the centralized one: {worst:e}");
    assert_eq!(c.rejections().total(), 0);
}

/// Monte Carlo over `runs` fixed seeds with dropped tracks: per-time sums of the fused NEES (6
/// states) after the warm-up.
fn dropped_montecarlo(sc: &Scenario, runs: usize, seed0: u64, p_drop: f64, hide: bool) -> (Vec<f64>, u64) {
    let k = sc.fusion_times_after(WARMUP_NS);
    let mut sum = vec![0.0; k];
    let mut gaps = 0;
    for r in 0..runs {
        let seed = seed0 + r as u64;
        let run = sc.run(seed, false);
        let (kept, _) = dropped(arrivals(sc, &run, Some(seed)), seed, p_drop, hide);
        let mut c = center(sc, 3);
        let mut it = kept.iter().peekable();
        let mut j = 0;
        for &tk in &run.fusion_times {
            while let Some(a) = it.next_if(|a| a.arrival_ns <= tk) {
                c.on_track(a.sensor, &a.track, a.arrival_ns).unwrap();
            }
            if tk < WARMUP_NS {
                continue;
            }
            let f = c.fuse(tk).unwrap();
            sum[j] += nees(&(run.truth(tk) - f.x), &f.p).unwrap();
            j += 1;
        }
        gaps += c.sequence_gaps();
    }
    (sum.iter().map(|s| s / runs as f64).collect(), gaps)
}

#[test]
fn with_dropped_tracks_the_fused_nees_is_in_band() {
    // Seeds 9000.. were not used to tune anything.
    let sc = issue3();
    const RUNS: usize = 100;
    let (lo, hi) = average_chi2_band(RUNS, 6, 0.95);
    let (honest, gaps) = dropped_montecarlo(&sc, RUNS, 9000, 0.1, false);
    let anees = honest.iter().sum::<f64>() / honest.len() as f64;
    let batch = batch_nees_test(&honest, 6, 0.95).unwrap();
    // For the record: the same drops hidden from the center (sequence numbers renumbered), the
    // old behaviour; its joint covariance is inexact (next test), its NEES here barely moves.
    let (hidden, _) = dropped_montecarlo(&sc, RUNS, 9000, 0.1, true);
    let anees_hidden = hidden.iter().sum::<f64>() / hidden.len() as f64;
    eprintln!("10 % of tracks dropped, {gaps} gaps over {RUNS} runs: ANEES {anees:.3} (band [{lo:.3}, {hi:.3}]), batch {batch:?}");
    eprintln!("same drops, gaps hidden from the center: ANEES {anees_hidden:.3}, batch {:?}", batch_nees_test(&hidden, 6, 0.95));
    assert!(gaps > 1000);
    // Honest: in band, and not overconfident by the batch-means test either (CI while
    // resynchronising errs on the safe side).
    assert!(anees >= lo && anees <= hi, "ANEES {anees} outside [{lo}, {hi}]");
    assert!(batch.mean <= batch.band.1, "{batch:?}");
}

#[test]
fn the_joint_covariance_matches_each_tracker_exactly_through_gaps_and_hiding_them_breaks_it() {
    // After every accepted track, the center's P_ii must be the tracker's own P (it is recomputed
    // from K, H, R): exact through reordering and fallbacks. With the gaps hidden it is not.
    let sc = issue3();
    let run = sc.run(47, false);
    let worst = |hide: bool| {
        let (kept, _) = dropped(arrivals(&sc, &run, Some(47)), 47, 0.05, hide);
        let mut c = center(&sc, 3);
        let mut w = 0.0f64;
        for a in &kept {
            let acc = c.on_track(a.sensor, &a.track, a.arrival_ns).unwrap();
            if acc.held || a.track.t_ns < WARMUP_NS {
                continue;
            }
            let (sensors, _, cov) = c.joint_at(a.track.t_ns).unwrap();
            let i = sensors.iter().position(|&x| x == a.sensor).unwrap();
            w = w.max((cov.block(i, i) - a.track.p).abs().max() / a.track.p.abs().max());
        }
        w
    };
    let (exact, hidden) = (worst(false), worst(true));
    eprintln!("worst relative |P_ii − P_tracker| after 1 s: {exact:e} with sequence numbers, {hidden:e} with the gaps hidden");
    assert!(exact < 1e-9, "{exact}");
    assert!(hidden > 1e-3, "{hidden}");
}

#[test]
fn a_track_refused_for_bad_input_is_a_gap_and_a_stale_one_is_refused() {
    let sc = issue3();
    let run = sc.run(46, false);
    let arr = arrivals(&sc, &run, None);
    let mut c = center(&sc, 3);
    let mut spoiled = None;
    for a in &arr {
        if a.sensor == 1 && a.track.seq == 30 {
            let mut bad = a.track.clone();
            bad.x[0] = f64::NAN;
            assert!(matches!(c.on_track(1, &bad, a.arrival_ns), Err(Rejection::BadInput { .. })));
            spoiled = Some(a);
            continue;
        }
        c.on_track(a.sensor, &a.track, a.arrival_ns).unwrap();
        if a.sensor == 1 && a.track.seq == 31 {
            let st = c.sensor_status()[1];
            assert!(!st.exact && st.gaps == 1 && st.fallbacks == 1, "{st:?}");
        }
    }
    // The good copy of the spoiled track comes too late for its chain.
    let a = spoiled.unwrap();
    let now = c.now_ns().unwrap();
    assert!(c.on_track(1, &a.track, now).is_err());
    let st = c.sensor_status();
    assert!(st.iter().all(|s| s.exact), "resynchronised by the end: {st:?}");
    assert_eq!((st[1].gaps, st[0].gaps, st[2].gaps), (1, 0, 0));
    let _: Matrix<6, 6> = c.fuse(now).unwrap().p;
}
