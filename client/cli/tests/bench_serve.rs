//! `foresight bench serve --json` end to end: the real CLI starts its embedded daemon, trains
//! the first model, measures every phase and baseline, and reports the goals. Timing values
//! are not asserted (benchmarks carry the targets); the test guards that the benchmark runs
//! and that its figures are consistent with each other.

use foresight_testkit::foresight_cli;

#[test]
fn bench_serve_reports_every_phase_and_baseline() {
    let out = std::process::Command::new(foresight_cli())
        .args(["--json", "bench", "serve", "--queries", "30"])
        .env("RUST_LOG", "warn")
        .output()
        .expect("run foresight bench serve");
    assert!(
        out.status.success(),
        "bench serve failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line = stdout.lines().last().expect("a JSON line");
    let r: serde_json::Value = serde_json::from_str(line).expect("bench serve prints JSON");
    let u = |path: &[&str]| {
        let mut v = &r;
        for p in path {
            v = &v[*p];
        }
        v.as_f64()
            .unwrap_or_else(|| panic!("{path:?} missing in {line}"))
    };
    for phase in ["idle", "busy"] {
        assert_eq!(u(&[phase, "queries"]), 30.0);
        assert!(u(&[phase, "p99_us"]) >= u(&[phase, "p50_us"]));
        assert!(u(&[phase, "p50_us"]) > u(&[phase, "overhead_p50_us"]));
        assert!(
            u(&[phase, "model_version"]) >= 1.0,
            "served a trained model"
        );
    }
    assert!(
        u(&["busy", "training_share"]) > 0.0,
        "the busy phase overlapped training"
    );
    assert_eq!(u(&["raw_wait_us"]), u(&["idle", "planning_p50_us"]));
    assert!(u(&["raw_p50_us"]) > 0.0 && u(&["raw_after_wait_p50_us"]) > 0.0);
    let ratio = u(&["goals", "overhead_vs_raw"]);
    let expected = u(&["idle", "overhead_p50_us"]) / u(&["raw_after_wait_p50_us"]);
    assert!((ratio - expected).abs() < 1e-9, "{ratio} vs {expected}");
    assert_eq!(r["goals"]["overhead_ok"].as_bool(), Some(ratio <= 1.5));
    // Every ingest was acknowledged; group commit needs fewer fsyncs than ingests.
    assert_eq!(
        u(&["store_always", "fsyncs"]),
        u(&["store_always", "ingests"])
    );
    assert!(u(&["store_group", "fsyncs"]) < u(&["store_group", "ingests"]));
}
