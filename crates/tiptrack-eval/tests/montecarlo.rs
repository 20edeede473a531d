//! Monte Carlo results are a function of the seeds only: the same for any number of workers.

use tiptrack_eval::montecarlo::{run, Config};
use tiptrack_sim::Scenario;

#[test]
fn results_do_not_depend_on_the_number_of_workers() {
    let mut sc = Scenario::builtin("ultrasound").unwrap();
    sc.duration_s = 4.0;
    let mut cfg = Config::new(sc, 3, 42);
    let one = run(&cfg, &|_, _| {}).unwrap();
    cfg.workers = 3;
    let calls = std::sync::atomic::AtomicUsize::new(0);
    let three = run(&cfg, &|done, total| {
        assert!(done <= total && total == 3);
        calls.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    })
    .unwrap();
    assert_eq!(calls.into_inner(), 3);
    let names: Vec<&str> = one.methods.iter().map(|m| m.name).collect();
    assert_eq!(names, ["em_raw", "optical_rigid", "fused", "fused_independent", "fused_ci", "centralized", "patent", "tiptrack", "oracle"]);
    for (a, b) in one.methods.iter().zip(&three.methods) {
        assert_eq!(a.summary, b.summary, "{}", a.name);
        assert_eq!(a.errors_mm, b.errors_mm);
    }
}

#[test]
fn zero_runs_or_workers_are_refused() {
    let mut cfg = Config::new(Scenario::builtin("async-linear").unwrap(), 0, 1);
    assert!(run(&cfg, &|_, _| {}).unwrap_err().to_string().contains("runs"));
    cfg.runs = 1;
    cfg.workers = 0;
    assert!(run(&cfg, &|_, _| {}).unwrap_err().to_string().contains("workers"));
}
