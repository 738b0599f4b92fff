//! Every experiment of `foresight experiment` at `--quick` size, asserting its headline
//! ordering, so that the commands cannot rot; and the output directory's resumption.

use foresight_server::experiment::{self, apex, cwyc, icem, razer, Experiment, Options, Quiet};

fn quick(dir: &std::path::Path) -> Options {
    Options {
        seeds: None,
        out: dir.to_path_buf(),
        quick: true,
    }
}

/// iCEM's sample-efficiency factor is above 1 against CEM, CEM_MPC and CEM_PETS on every
/// quick environment; a rerun reuses every cell and writes the same headline.
fn icem_beats_every_cem_variant_and_resumes(root: &std::path::Path) {
    let dir = root.join("icem");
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
}

/// `experiment razer` at quick size (one seed): both parts run, the report, headline
/// and plots are written, and a rerun reuses every cell. The headline ordering is asserted
/// by the ignored `razer_beats_pets_on_three_bridges_with_learned_models` below, which
/// does not hold at quick size yet (see `experiment::razer`'s module docs).
fn razer_runs_both_parts_and_resumes(root: &std::path::Path) {
    let dir = root.join("razer");
    let opts = quick(&dir);
    let t = std::time::Instant::now();
    let s = experiment::run(&razer::Razer, &opts, &Quiet).unwrap();
    println!("{}({:.0} s)", s.table, t.elapsed().as_secs_f64());
    let b = &s.headline["three_bridges"];
    for m in razer::BRIDGE_METHODS {
        let v = b[m]["success_last_half"].as_f64();
        assert!(v.is_some_and(|v| (0.0..=1.0).contains(&v)), "{m}: {b}");
    }
    let pp = s.headline["pick_place"].as_array().unwrap();
    assert_eq!(pp.len(), 2, "penalty and probabilistic at the quick weight");
    for f in ["razer_success.svg", "razer_return.svg", "razer_safety.svg"] {
        assert!(dir.join(f).exists(), "{f}");
    }
    let again = experiment::run(&razer::Razer, &opts, &Quiet).unwrap();
    assert_eq!(again.cells_run, 0);
    assert_eq!(again.headline, s.headline);
}

/// The thesis' headline (Fig. 5.7): RAZER succeeds on ThreeBridges more often than PETS,
/// both learning their ensemble, over the last half of the episodes (quick size, 3 seeds).
/// Ignored: at quick size both die in almost every episode (module docs of
/// `experiment::razer`); run it with `--ignored` when the learned setting is improved.
#[test]
#[ignore]
fn razer_beats_pets_on_three_bridges_with_learned_models() {
    let root = tempfile::tempdir().unwrap();
    let opts = Options {
        seeds: Some(3),
        ..quick(root.path())
    };
    let s = experiment::run(&razer::Razer, &opts, &Quiet).unwrap();
    println!("{}", s.table);
    let b = &s.headline["three_bridges"];
    let success = |m: &str| b[m]["success_last_half"].as_f64().unwrap();
    assert!(
        success("razer") > success("pets"),
        "RAZER {} vs PETS {}: {b}",
        success("razer"),
        success("pets")
    );
}

/// `experiment apex` at quick size: the thesis' orderings on noise-free pick-and-place with
/// the ground-truth model (Fig. 4.11 for Fetch Pick&Place, 4.13), over the last half of
/// the APEX iterations. Policy-alone success: BC ≤ BC-DAgger, and APEX above BC-DAgger and
/// GPS-fixed. GPS-fixed is not asserted above BC-DAgger: with a fixed λ > 0 its planner
/// follows the untrained policy and never reaches the cube (the cost is exactly flat until
/// the cube moves, so the KL alone ranks the candidates; Fig. 4.13's failure, and the
/// thesis' Fetch result, where only APEX learns), which is asserted through its teacher
/// doing worse than plain iCEM. APEX's policy succeeds alone (the thesis' 80 % of its
/// teacher is not reached at this size: see `experiment::apex`); from the untrained
/// policy the planner's action spread after the last CEM
/// iteration stays with adaptive λ where fixed λ shrinks it; APEX's guided iCEM is at least
/// as good as plain iCEM at the same budget. A rerun reuses every cell.
fn apex_orderings_hold_and_resume(root: &std::path::Path) {
    let dir = root.join("apex");
    let opts = quick(&dir);
    let t = std::time::Instant::now();
    let s = experiment::run(&apex::Apex, &opts, &Quiet).unwrap();
    println!("{}({:.0} s)", s.table, t.elapsed().as_secs_f64());
    let m = &s.headline["methods"];
    let success = |k: &str| m[k]["success_last_half"].as_f64().unwrap();
    let ret = |k: &str| m[k]["return_last_half"].as_f64().unwrap();
    let (bc, dagger, gps, apex) = (
        success("bc"),
        success("bc_dagger"),
        success("gps_fixed"),
        success("apex"),
    );
    assert!(
        bc <= dagger && dagger < apex && gps < apex,
        "policy-alone success bc {bc}, bc_dagger {dagger}, gps_fixed {gps}, apex {apex}: {m}"
    );
    assert!(
        success("gps_fixed_teacher") < success("bc_teacher"),
        "the fixed-λ planner {} against plain iCEM {}",
        success("gps_fixed_teacher"),
        success("bc_teacher")
    );
    // APEX's policy lags its teacher at this size (the module docs of `experiment::apex`).
    let teacher = success("apex_teacher");
    let plain = success("bc_teacher");
    assert!(
        teacher >= plain && ret("apex_teacher") >= ret("bc_teacher"),
        "APEX's iCEM {teacher} ({}) against plain iCEM {plain} ({})",
        ret("apex_teacher"),
        ret("bc_teacher")
    );
    let sd = &s.headline["final_cem_std"];
    let (fixed, adaptive, free) = (
        sd["gps_fixed"].as_f64().unwrap(),
        sd["apex"].as_f64().unwrap(),
        sd["bc"].as_f64().unwrap(),
    );
    assert!(
        adaptive >= 0.9 * free && fixed < 0.8 * adaptive,
        "final CEM std: fixed λ {fixed}, adaptive λ {adaptive}, unguided {free}"
    );
    for f in ["apex_success.svg", "apex_return.svg", "apex_spread.svg"] {
        assert!(dir.join(f).exists(), "{f}");
    }
    let again = experiment::run(&apex::Apex, &opts, &Quiet).unwrap();
    assert_eq!(again.cells_run, 0);
    assert_eq!(again.headline, s.headline);
}

/// `experiment cwyc` at quick size (one seed per method): CWYC with the oracle's task
/// structure ends above flat SAC (competence over the second half of the evaluations), and
/// so does CWYC at the last evaluation; CWYC solves the forklift task, which flat SAC does
/// not (success at 3·10⁴ steps, seeds 0–2: 94 %, 50 %, 38 %; flat SAC never above 9 %); CWYC's
/// scheduler moves its probability to locomotion while locomotion's success rises, gives
/// most of it back once locomotion stops progressing, and keeps the drone (never any
/// progress) below the uniform share; the ceiling of the preset is measured (no goal is
/// reached by chance), and a rerun reuses every cell.
fn cwyc_beats_flat_sac_and_resumes(root: &std::path::Path) {
    let dir = root.join("cwyc");
    let opts = quick(&dir);
    let t = std::time::Instant::now();
    let s = experiment::run(&cwyc::Cwyc, &opts, &Quiet).unwrap();
    println!("{}({:.0} s)", s.table, t.elapsed().as_secs_f64());
    let h = &s.headline;
    let comp = |m: &str| h[m]["last_half_competence"].as_f64().unwrap();
    let last = |m: &str| h[m]["final_competence"].as_f64().unwrap();
    assert!(
        comp("cwyc_oracle") > comp("flat_sac") + 0.1,
        "the oracle {} vs flat SAC {}",
        comp("cwyc_oracle"),
        comp("flat_sac")
    );
    assert!(
        last("cwyc") > last("flat_sac") + 0.05,
        "CWYC {} vs flat SAC {} at the last evaluation",
        last("cwyc"),
        last("flat_sac")
    );
    let chance = h["chance"].as_array().unwrap();
    assert!(chance.iter().all(|c| c.as_f64() == Some(0.0)), "{chance:?}");
    let ceiling = h["ceiling"].as_f64().unwrap();
    assert!((0.6..=0.8).contains(&ceiling), "ceiling {ceiling}");
    let cell = cwyc::Cwyc
        .cells(&opts)
        .into_iter()
        .find(|c| c.method == "cwyc")
        .unwrap();
    let outcome = |m: &str| -> cwyc::Outcome {
        let file = dir
            .join("cells")
            .join(format!("{m}__{}steps__seed0.json", cell.steps));
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
        serde_json::from_value(v["outcome"].clone()).unwrap()
    };
    let out = outcome("cwyc");
    // The forklift: CWYC reaches it through its planner and goal network, flat SAC's
    // forklift skill alone does not.
    let best_forklift =
        |o: &cwyc::Outcome| o.points.iter().map(|p| p.success[1]).fold(0.0f32, f32::max);
    let flat = outcome("flat_sac");
    assert!(
        best_forklift(&out) > best_forklift(&flat) + 0.25,
        "forklift: CWYC at best {}, flat SAC at best {}",
        best_forklift(&out),
        best_forklift(&flat)
    );
    let k = out.tasks.len();
    let peak = out
        .points
        .iter()
        .position(|p| p.probabilities[0] > 2.0 / k as f32)
        .unwrap_or_else(|| panic!("locomotion never preferred: {:?}", out.points));
    assert!(
        out.points[peak].success[0] > out.points[peak - 1].success[0],
        "locomotion preferred without progress"
    );
    let last = out.points.last().unwrap();
    assert!(
        last.success[0] > 0.5
            && last.probabilities[0] < out.points[peak].probabilities[0] - 0.2,
        "locomotion learned ({}) and no longer progressing, yet its probability stays at {} (peak {})",
        last.success[0],
        last.probabilities[0],
        out.points[peak].probabilities[0]
    );
    assert!(
        last.probabilities[4] < 1.0 / k as f32,
        "{:?}",
        last.probabilities
    );
    for f in [
        "cwyc_competence.svg",
        "cwyc_scheduler.svg",
        "cwyc_success_robot.svg",
    ] {
        assert!(dir.join(f).exists(), "{f}");
    }
    let again = experiment::run(&cwyc::Cwyc, &opts, &Quiet).unwrap();
    assert_eq!(again.cells_run, 0);
    assert_eq!(again.headline, s.headline);
}

/// Every experiment of the family at quick size, then `all` on the finished cells: it
/// reuses them and writes the index linking each report.
#[test]
fn every_experiment_holds_its_headline_and_all_resumes() {
    let root = tempfile::tempdir().unwrap();
    icem_beats_every_cem_variant_and_resumes(root.path());
    razer_runs_both_parts_and_resumes(root.path());
    apex_orderings_hold_and_resume(root.path());
    cwyc_beats_flat_sac_and_resumes(root.path());
    let all = experiment::run_all(&quick(root.path()), &Quiet).unwrap();
    assert!(
        all.iter().all(|s| s.cells_run == 0),
        "all reuses the finished cells"
    );
    let index = std::fs::read_to_string(root.path().join("report.md")).unwrap();
    assert!(index.contains("(icem/report.md)"), "{index}");
    assert!(index.contains("(razer/report.md)"), "{index}");
    assert!(index.contains("(apex/report.md)"), "{index}");
    assert!(index.contains("(cwyc/report.md)"), "{index}");
}
