//! A tracked patient reference (`ReferenceToOpticalTracker`): the tip is given relative to it
//! while the patient and the camera move; its loss is reported and handled as configured.

use nalgebra::{Rotation3, Vector3};
use tiptrack_estimator::{
    Estimator, EstimatorConfig, Mat4, ReferenceLost, Sample, SensorConfig, SensorKind, IDENTITY,
};

const MS: i64 = 1_000_000;

fn pose(angle: f64, t: [f64; 3]) -> Mat4 {
    let r = Rotation3::from_axis_angle(&Vector3::y_axis(), angle);
    let mut m = IDENTITY;
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = r[(i, j)];
        }
        m[i][3] = t[i];
    }
    m
}

fn mul(a: &Mat4, b: &Mat4) -> Mat4 {
    std::array::from_fn(|i| std::array::from_fn(|j| (0..4).map(|k| a[i][k] * b[k][j]).sum()))
}

/// PLUS's device-set names: a stylus and a reference on the Polaris, a pointer on the Aurora whose
/// field generator is registered to the patient (`to_reference`, fixed).
fn config(on_lost: ReferenceLost) -> EstimatorConfig {
    let reference = SensorConfig::new(
        "Reference",
        "ReferenceToOpticalTracker",
        SensorKind::Reference,
    );
    let mut stylus = SensorConfig::new("Stylus", "StylusToOpticalTracker", SensorKind::Optical);
    stylus.tip_offset_mm = [0.0, 0.0, 150.0];
    let mut pointer = SensorConfig::new("Pointer", "PointerToEmTracker", SensorKind::Em);
    pointer.clock_offset_ms = Some(0.0);
    let mut c = EstimatorConfig::with_sensors(vec![reference, stylus, pointer]);
    c.method = tiptrack_estimator::Method::Fused;
    c.on_reference_lost = on_lost;
    c
}

/// The patient (and its reference) sways and turns in the camera's frame; the stylus tip rests on
/// it at `tip` (Reference), the EM pointer reads the same point in its registered frame. Every
/// 20 ms; the reference sent last in each frame, as PLUS may.
fn feed(e: &mut Estimator, from_ms: i64, to_ms: i64, tip: [f64; 3], with_reference: bool) {
    for k in (from_ms / 20)..(to_ms / 20) {
        let t = k * 20 * MS;
        let s = t as f64 * 1e-9;
        let reference = pose(0.3 * (2.0 * s).sin(), [40.0 * s.sin(), 10.0 * s, -1500.0]);
        // The stylus turned 0.2 rad about y, its tip 150 mm along its z axis, resting on `tip`.
        let origin = Vector3::from(tip)
            - Rotation3::from_axis_angle(&Vector3::y_axis(), 0.2) * Vector3::new(0.0, 0.0, 150.0);
        let tool_in_ref = pose(0.2, origin.into());
        e.on_sample(
            1,
            t,
            t + 5 * MS,
            &Sample::Pose {
                matrix: mul(&reference, &tool_in_ref),
            },
        );
        e.on_sample(
            2,
            t,
            t + 5 * MS,
            &Sample::Pose {
                matrix: pose(0.0, tip),
            },
        );
        if with_reference {
            e.on_sample(0, t, t + 6 * MS, &Sample::Pose { matrix: reference });
        }
    }
}

#[test]
fn the_tip_is_given_relative_to_the_moving_reference() {
    for method in [
        tiptrack_estimator::Method::Fused,
        tiptrack_estimator::Method::Tiptrack,
    ] {
        let mut c = config(ReferenceLost::Hold);
        c.method = method;
        let mut e = Estimator::new(&c).unwrap();
        let tip = [12.0, -30.0, 80.0];
        feed(&mut e, 0, 3000, tip, true);
        let out = e.output(2990 * MS).expect("an output");
        let err: f64 = (0..3)
            .map(|i| (out.tip_to_reference[i][3] - tip[i]).powi(2))
            .sum::<f64>()
            .sqrt();
        // The camera sees the tip sweep 40 mm and turn 17°: relative to the reference it stays put
        // (noise-free samples; the reference is held one frame at most before its pose arrives).
        assert!(
            err < 0.5,
            "{method:?}: tip {:?} vs {tip:?}: {err:.3} mm",
            out.tip_to_reference
        );
        let s = e.status();
        assert_eq!(s[0].reference.as_ref().unwrap().state, "ok");
        assert!(
            s[0].updates > 100 && s[1].updates > 100 && s[2].updates > 100,
            "{s:?}"
        );
        assert!(
            out.sources.contains(&1) && out.sources.contains(&2),
            "both sensors fused: {:?}",
            out.sources
        );
        // The reference's own error is in the optical tip's covariance: larger than the stylus alone.
        assert!(out.position_cov[0][0] > 0.0);
    }
}

#[test]
fn a_lost_reference_is_reported_and_the_output_holds_or_stops_as_configured() {
    for on_lost in [ReferenceLost::Hold, ReferenceLost::Stop] {
        let mut e = Estimator::new(&config(on_lost)).unwrap();
        let tip = [0.0, 0.0, 50.0];
        feed(&mut e, 0, 2000, tip, true);
        feed(&mut e, 2000, 3000, tip, false);
        let s = e.status();
        assert_eq!(s[0].reference.as_ref().unwrap().state, "lost", "{:?}", s[0]);
        // 50 stylus poses in the second without it; those within the reference's 200 ms stale
        // timeout of its last pose are mapped by that pose (held), the rest refused.
        assert!(
            s[1].without_reference >= 40,
            "stylus poses refused without the reference: {:?}",
            s[1]
        );
        assert!(s[1].rejected >= s[1].without_reference);
        let out = e.output(2990 * MS);
        match on_lost {
            // The EM pointer (registered to the patient, not through the marker) carries on.
            ReferenceLost::Hold => {
                let out = out.expect("held: the EM pointer still gives the tip");
                assert_eq!(out.sources, vec![2], "{:?}", out.sources);
            }
            ReferenceLost::Stop => assert!(out.is_none(), "stopped while the reference is lost"),
        }
        // Seen again: back to ok, the loss counted once.
        feed(&mut e, 3000, 3500, tip, true);
        let s = e.status();
        let r = s[0].reference.as_ref().unwrap();
        assert_eq!((r.state, r.lost_events), ("ok", 1), "{r:?}");
        assert!(e.output(3490 * MS).is_some());
    }
}

#[test]
fn a_reference_configuration_that_contradicts_itself_is_refused_naming_the_key() {
    let err = |c: &EstimatorConfig| {
        Estimator::new(c)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default()
    };
    let mut c = config(ReferenceLost::Hold);
    c.sensors[1].to_reference = pose(0.0, [1.0, 0.0, 0.0]);
    let e = err(&c);
    assert!(
        e.contains("sensors[1].to_reference") && e.contains("sensor \"Stylus\"") && e.contains("follows_reference = false"),
        "{e}"
    );
    let mut c = config(ReferenceLost::Hold);
    c.sensors[0].tip_offset_mm = [0.0, 0.0, 10.0];
    assert!(
        err(&c).contains("sensors[0].tip_offset_mm"),
        "{}",
        err(&c)
    );
    let mut c = config(ReferenceLost::Hold);
    c.sensors.push(SensorConfig::new(
        "Ref2",
        "Ref2ToOpticalTracker",
        SensorKind::Reference,
    ));
    assert!(err(&c).contains("second tracked reference"), "{}", err(&c));
    let mut c = config(ReferenceLost::Hold);
    c.sensors.remove(0);
    c.sensors[1].follows_reference = Some(true);
    assert!(
        err(&c).contains("follows_reference") && err(&c).contains("no tracked reference"),
        "{}",
        err(&c)
    );
    // From TOML-like JSON: kind "reference", on_reference_lost "stop".
    let c = EstimatorConfig::from_json(
        r#"{"on_reference_lost":"stop","sensors":[{"name":"Reference","device":"ReferenceToOpticalTracker","kind":"reference"},
            {"name":"Stylus","device":"StylusToOpticalTracker","kind":"optical"}]}"#,
    )
    .unwrap();
    assert_eq!(c.on_reference_lost, ReferenceLost::Stop);
    assert!(c.follows_reference(1) && !c.follows_reference(0));
}
