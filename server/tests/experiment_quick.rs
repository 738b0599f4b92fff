//! Every experiment of `foresight experiment` at `--quick` size, asserting its headline
//! ordering, so that the commands cannot rot; and the output directory's resumption.

use foresight_server::experiment::{self, icem, Options, Quiet};

fn quick(dir: &std::path::Path) -> Options {
    Options {
        seeds: None,
        out: dir.to_path_buf(),
        quick: true,
    }
}

/// iCEM's sample-efficiency factor is above 1 against CEM, CEM_MPC and CEM_PETS on every
/// quick environment; a rerun reuses every cell and writes the same headline; `all`
/// (here on the finished cells) writes the index linking the report.
#[test]
fn icem_beats_every_cem_variant_and_resumes() {
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("icem");
    let opts = quick(&dir);
    let t = std::time::Instant::now();
    let s = experiment::run(&icem::Icem, &opts, &Quiet).unwrap();
    println!("{}({:.0} s)", s.table, t.elapsed().as_secs_f64());
    assert!(s.cells_run > 0 && s.cells_reused == 0);
    let envs = s.headline["envs"].as_array().unwrap();
    assert_eq!(envs.len(), 2);
    for e in envs {
        for k in icem::CEM_VARIANTS {
            let f = &e["icem_factor"][icem::kind_name(k)];
            let v = f["value"].as_f64();
            assert!(
                v.is_some_and(|v| v > 1.0),
                "{}: iCEM's factor against {k:?} is {f} (reach {})",
                e["env"],
                e["reach"]
            );
        }
    }
    let md = std::fs::read_to_string(dir.join("report.md")).unwrap();
    assert!(md.contains("foresight experiment icem --quick") && md.contains("icem_cartpole.svg"));
    assert!(dir.join("icem_reacher.svg").exists());

    let again = experiment::run(&icem::Icem, &opts, &Quiet).unwrap();
    assert_eq!(again.cells_run, 0);
    assert_eq!(again.cells_reused, s.cells_run);
    assert_eq!(again.headline, s.headline);

    let all = experiment::run_all(&quick(root.path()), &Quiet).unwrap();
    assert!(
        all.iter().all(|s| s.cells_run == 0),
        "all reuses the finished cells"
    );
    let index = std::fs::read_to_string(root.path().join("report.md")).unwrap();
    assert!(index.contains("(icem/report.md)"), "{index}");
}
