//! `nesypr eval` end to end on the real assets (the CI smoke evaluation), and the committed
//! caches it relies on: optimal lengths and the VirtualHome split.

use std::path::Path;
use std::process::Command;

use nesypr::eval::optimal::{OPTIMAL_FILE, Optimal};
use nesypr::eval::suite::{HARDEST_TASKS, SPLIT_FILE, VhSplit, task_type};
use nesypr::eval::{Loop, RunResult};
use nesypr::train::TrainConfig;

/// Runs `nesypr eval ARGS --out OUT` and reads back `OUT/SUITE/LABEL.json`.
fn eval_as(out: &Path, label: &str, args: &[&str]) -> RunResult {
    let o = Command::new(env!("CARGO_BIN_EXE_nesypr"))
        .arg("eval")
        .args(args)
        .arg("--out")
        .arg(out)
        .output()
        .expect("run nesypr");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let suite = args[args.iter().position(|&a| a == "--suite").unwrap() + 1];
    let json = out.join(suite).join(format!("{label}.json"));
    let text = std::fs::read_to_string(&json).unwrap_or_else(|e| panic!("{}: {e}", json.display()));
    serde_json::from_str(&text).expect("results parse")
}

/// The same, with the label `--config`, `--drop` and `--continual` give.
fn eval(out: &Path, args: &[&str]) -> RunResult {
    let config = args[args.iter().position(|&a| a == "--config").unwrap() + 1];
    let continual = if args.contains(&"--continual") {
        "-continual"
    } else {
        ""
    };
    let drop = args
        .iter()
        .position(|&a| a == "--drop")
        .map_or(String::new(), |i| {
            format!(
                "-drop{}",
                (args[i + 1].parse::<f64>().unwrap() * 100.0).round()
            )
        });
    eval_as(out, &format!("{config}{drop}{continual}"), args)
}

#[test]
fn planner_open_loop_smoke_with_continual_phases() {
    let dir = tempfile::tempdir().unwrap();
    let r = eval(
        dir.path(),
        &[
            "--suite",
            "minecraft",
            "--config",
            "planner",
            "--seeds",
            "2",
            "--limit",
            "6",
            "--phases",
            "3",
            "--continual",
        ],
    );
    assert_eq!(r.mode, Loop::Open);
    assert_eq!(
        r.sets.iter().map(|s| s.set.as_str()).collect::<Vec<_>>(),
        ["train", "test"]
    );
    let test = &r.sets[1];
    assert_eq!((test.tasks, test.of, test.streams.len()), (6, 389, 2));
    // The file keeps order 0's per-task records, every order's metrics.
    assert_eq!(test.streams[0].records.len(), 6);
    assert!(test.streams[1].records.is_empty());
    // A complete planner on full observations solves every solvable task, optimally or close.
    assert_eq!(
        (test.csr.mean, test.cgc.mean, test.exe.mean),
        (100.0, 100.0, 100.0)
    );
    assert!(test.spl.mean > 0.5 && test.spl.mean <= 1.0);
    assert!(test.streams[0].records.iter().all(|t| t.optimal.is_some()));
    // It does not adapt: every transfer metric is 0.
    for s in &test.streams {
        let c = s.continual.as_ref().expect("continual analysis");
        assert_eq!(c.len(), 3);
        assert!(c.iter().all(|p| p.sr == 100.0
            && p.fwt == 0.0
            && p.bwt == 0.0
            && p.fr == 0.0
            && p.rr == 0.0));
    }
    for f in [
        "minecraft/planner-continual.md",
        "minecraft/csr-test.svg",
        "README.md",
    ] {
        assert!(dir.path().join(f).is_file(), "{f}");
    }
    let md = std::fs::read_to_string(dir.path().join("README.md")).unwrap();
    assert!(
        md.contains("paper: NeSyPr (app:tab:main:open, line 1881) | test | | 65.2 ± 1.4"),
        "{md}"
    );
}

#[test]
fn incomplete_observations_break_the_planner() {
    let dir = tempfile::tempdir().unwrap();
    let full = eval(
        dir.path(),
        &[
            "--suite",
            "minecraft",
            "--config",
            "planner",
            "--seeds",
            "1",
            "--limit",
            "20",
            "--sets",
            "test",
        ],
    );
    let half = eval(
        dir.path(),
        &[
            "--suite",
            "minecraft",
            "--config",
            "planner",
            "--seeds",
            "1",
            "--limit",
            "20",
            "--sets",
            "test",
            "--drop",
            "0.5",
        ],
    );
    assert_eq!(full.sets[0].csr.mean, 100.0);
    let recs = &half.sets[0].streams[0].records;
    assert!(recs.iter().all(|t| t.dropped > 0));
    assert!(
        half.sets[0].csr.mean < 100.0,
        "half the facts gone, yet every plan worked"
    );
    // `--summary` rebuilds the page from the recorded runs alone.
    std::fs::remove_file(dir.path().join("README.md")).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_nesypr"))
        .args(["eval", "--summary", "--out"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let md = std::fs::read_to_string(dir.path().join("README.md")).unwrap();
    assert!(
        md.contains("| planner | test | 100.0 ± 0.0 (20 tasks) |"),
        "{md}"
    );
    assert!(md.contains("Success (%) within a time budget"), "{md}");
}

#[test]
fn planner_closed_loop_smoke() {
    let dir = tempfile::tempdir().unwrap();
    let r = eval(
        dir.path(),
        &[
            "--suite",
            "virtualhome-behavior",
            "--config",
            "planner",
            "--seeds",
            "1",
            "--limit",
            "3",
            "--sets",
            "unseen",
        ],
    );
    assert_eq!(r.mode, Loop::Closed);
    let s = &r.sets[0];
    assert_eq!((s.tasks, s.of), (3, 52));
    assert_eq!(s.csr.mean, 100.0);
    // Each step re-plans from the observed state and takes one action: the episode is as
    // long as the plan.
    for t in &s.streams[0].records {
        assert_eq!(t.score.steps, t.score.executable);
        assert!(t.score.steps >= t.optimal.unwrap());
    }
}

#[test]
fn bad_options_are_clear_errors() {
    let o = Command::new(env!("CARGO_BIN_EXE_nesypr"))
        .args(["eval", "--suite", "blocksworld"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("unknown suite 'blocksworld'"));
    let o = Command::new(env!("CARGO_BIN_EXE_nesypr"))
        .args(["eval", "--suite", "virtualhome-behavior", "--drop", "0.3"])
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&o.stderr).contains("open-loop suites only"));
}

#[test]
fn fast_downward_needs_its_script_named() {
    let o = Command::new(env!("CARGO_BIN_EXE_nesypr"))
        .args(["eval", "--suite", "minecraft", "--config", "fast-downward"])
        .args(["--limit", "1", "--seeds", "1", "--sets", "test", "--out"])
        .arg(tempfile::tempdir().unwrap().path())
        .env_remove("NESYPR_FD")
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("NESYPR_FD must name"), "{err}");
}

#[test]
fn committed_split_follows_its_rule() {
    let opt = Optimal::read(Path::new(OPTIMAL_FILE)).unwrap();
    let problems: Vec<(String, Option<usize>)> = nesypr::eval::run::virtualhome_problems()
        .unwrap()
        .into_iter()
        .map(|p| {
            let l = opt.length(&p).unwrap();
            (p, l)
        })
        .collect();
    assert_eq!(problems.len(), 338);
    let split = VhSplit::read(Path::new(SPLIT_FILE)).unwrap();
    assert_eq!(split, VhSplit::derive(&problems));
    assert_eq!(
        (split.train.len(), split.seen.len(), split.unseen.len()),
        (77, 112, 52)
    );
    assert_eq!((split.unsolvable.len(), split.trivial.len()), (8, 32));
    let train_types: std::collections::HashSet<&str> = split
        .train
        .iter()
        .map(|p| nesypr::eval::suite::task_type(p))
        .collect();
    assert!(
        split
            .unseen
            .iter()
            .all(|p| !train_types.contains(nesypr::eval::suite::task_type(p)))
    );
    assert!(split.seen.iter().all(|p| !split.train.contains(p)));
}

#[test]
fn optimal_cache_agrees_with_the_planner_on_a_sample() {
    let opt = Optimal::read(Path::new(OPTIMAL_FILE)).unwrap();
    assert_eq!(opt.lengths.len(), 1308);
    assert_eq!(
        opt.lengths
            .iter()
            .filter(|(k, v)| k.contains("minecraft_test") && v.is_none())
            .count(),
        11
    );
    for domain in ["minecraft", "rearrangement", "glibrearrangement"] {
        let sample: Vec<String> = opt
            .lengths
            .keys()
            .filter(|k| k.starts_with(&format!("pddlgym/{domain}")))
            .step_by(37)
            .cloned()
            .collect();
        let mut fresh = Optimal::default();
        fresh
            .compute(&format!("pddlgym/{domain}.pddl"), &sample, &mut |_, _| {})
            .unwrap();
        for (k, v) in &fresh.lengths {
            assert_eq!(opt.lengths[k], *v, "{k}");
        }
    }
}

#[test]
fn nesypr_open_loop_smoke_on_the_minecraft_bundle() {
    let dir = tempfile::tempdir().unwrap();
    let r = eval_as(
        dir.path(),
        "full-applicable",
        &[
            "--suite",
            "minecraft",
            "--config",
            "full",
            "--constrain",
            "applicable",
            "--seeds",
            "1",
            "--limit",
            "2",
            "--sets",
            "test",
            "--max-tokens",
            "24",
        ],
    );
    assert_eq!(r.config, "full-applicable");
    let recs = &r.sets[0].streams[0].records;
    assert_eq!(recs.len(), 2);
    for t in recs {
        // One inference per task: the domain prefix and the task in, a short plan out.
        assert!(
            t.tokens_in > 400 && t.tokens_out > 0 && t.tokens_out <= 24,
            "{t:?}"
        );
        assert!(t.seconds > 0.0);
        // Applicable decoding: every emitted action but a last cut one executes.
        assert!(t.score.executable + 1 >= t.score.steps, "{t:?}");
    }
    assert!(dir.path().join("minecraft/full-applicable.md").is_file());
}

/// A task whose prompt does not fit the runtime fails its run with an error that names the
/// flag to raise (VirtualHome's prompts need ~3000 task tokens, more than the default).
#[test]
fn a_task_longer_than_max_task_tokens_names_the_flag() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().to_str().unwrap();
    let (ok, stdout, stderr) = nesypr_eval(&[
        "--suite",
        "minecraft",
        "--config",
        "without-cp",
        "--sets",
        "test",
        "--limit",
        "1",
        "--seeds",
        "1",
        "--max-tokens",
        "8",
        "--max-task-tokens",
        "16",
        "--out",
        out,
    ]);
    assert!(!ok, "{stdout}");
    assert!(
        stderr.contains("this runtime holds 16") && stderr.contains("--max-task-tokens"),
        "{stderr}"
    );
}

/// Runs `nesypr eval ARGS` and returns (success, stdout, stderr).
fn nesypr_eval(args: &[&str]) -> (bool, String, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_nesypr"))
        .arg("eval")
        .args(args)
        .output()
        .expect("run nesypr");
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stdout).into(),
        String::from_utf8_lossy(&o.stderr).into(),
    )
}

#[test]
fn a_batch_shares_one_pool_of_streams() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("results");
    let out_s = out.to_str().unwrap();
    let batch = dir.path().join("batch.txt");
    std::fs::write(
        &batch,
        format!(
            "# two runs, one pool\n\
             --suite minecraft --config planner --sets test,hardest --limit 4 --seeds 3 --out {out_s}\n\
             \n\
             --suite glibrearrangement --config planner-optimal --sets test --limit 3 --seeds 2 --out {out_s}\n"
        ),
    )
    .unwrap();
    let b = batch.to_str().unwrap();
    let (ok, stdout, stderr) = nesypr_eval(&["--batch", b, "--parallel", "3"]);
    assert!(ok, "{stderr}");
    assert!(stdout.contains("minecraft/planner: 24 tasks"), "{stdout}");
    assert!(
        stdout.contains("glibrearrangement/planner-optimal: 6 tasks"),
        "{stdout}"
    );
    let read = |f: &str| -> RunResult {
        serde_json::from_str(&std::fs::read_to_string(out.join(f)).unwrap()).unwrap()
    };
    let r = read("minecraft/planner.json");
    assert_eq!(r.meta.parallel, 3);
    assert!(r.meta.stream_s > 0.0);
    let seeds = |set: usize| -> Vec<u64> { r.sets[set].streams.iter().map(|s| s.seed).collect() };
    assert_eq!((seeds(0), seeds(1)), (vec![0, 1, 2], vec![0, 1, 2]));
    // The hardest set: the test problems with the longest optimal plans.
    let hard = &r.sets[1];
    assert_eq!((hard.set.as_str(), hard.of), ("hardest", HARDEST_TASKS));
    let opt = Optimal::read(Path::new(OPTIMAL_FILE)).unwrap();
    let shortest = hard.streams[0]
        .records
        .iter()
        .filter_map(|t| t.optimal)
        .min()
        .unwrap();
    let longer = opt
        .lengths
        .iter()
        .filter(|(k, v)| k.contains("minecraft_test") && v.is_some_and(|l| l > shortest))
        .count();
    assert!(longer < HARDEST_TASKS, "{shortest}: {longer} longer");
    assert_eq!(
        read("glibrearrangement/planner-optimal.json").sets[0]
            .spl
            .mean,
        1.0
    );

    // Past the deadline no stream starts: nothing is recorded, and the output says so.
    let empty = dir.path().join("empty");
    std::fs::write(
        &batch,
        format!(
            "--suite minecraft --config planner --limit 2 --seeds 1 --out {}\n",
            empty.display()
        ),
    )
    .unwrap();
    let (ok, stdout, stderr) = nesypr_eval(&["--batch", b, "--deadline", "0"]);
    assert!(ok, "{stderr}");
    assert!(
        stdout.contains("minecraft/planner: not run (deadline)"),
        "{stdout}"
    );
    assert!(!empty.join("minecraft/planner.json").exists());

    // A line is one run: the pool's options belong to the command.
    std::fs::write(&batch, "--suite minecraft --parallel 4\n").unwrap();
    let (ok, _, stderr) = nesypr_eval(&["--batch", b]);
    assert!(!ok);
    assert!(stderr.contains("batch.txt:1: --parallel"), "{stderr}");
}

#[test]
fn the_virtualhome_bundle_split_replaces_the_committed_one() {
    let (cfg, _) = TrainConfig::read(Path::new("models/virtualhome.toml")).unwrap();
    let committed = VhSplit::read(Path::new(SPLIT_FILE)).unwrap();
    let s = committed.adopt(&cfg, "models/virtualhome.toml").unwrap();
    // models/virtualhome.toml holds the committed split (tools/vh-split copies it: 77 / 112 /
    // 52, empty-goal problems already left out), so adopting it changes nothing.
    assert_eq!((s.train.len(), s.seen.len(), s.unseen.len()), (77, 112, 52));
    let sorted = |v: &[String]| {
        let mut v = v.to_vec();
        v.sort();
        v
    };
    for (got, want) in [
        (&s.train, &committed.train),
        (&s.seen, &committed.seen),
        (&s.unseen, &committed.unseen),
    ] {
        assert_eq!(sorted(got), sorted(want));
    }
    let gone: Vec<&String> = committed
        .trivial
        .iter()
        .chain(&committed.unsolvable)
        .collect();
    let sets = [&s.train, &s.seen, &s.unseen];
    for (i, a) in sets.iter().enumerate() {
        assert!(a.iter().all(|p| !gone.contains(&p)));
        assert!(a.iter().all(|p| p.starts_with("virtualhome/problem_pddl/")));
        for b in &sets[i + 1..] {
            assert!(a.iter().all(|p| !b.contains(p)));
        }
    }
    let train_types: std::collections::HashSet<&str> =
        s.train.iter().map(|p| task_type(p)).collect();
    assert!(
        s.unseen_types
            .iter()
            .all(|t| !train_types.contains(t.as_str()))
    );
    assert_eq!(s.behavior_groups, committed.behavior_groups);
    let mut no_vh = cfg.clone();
    no_vh.domains.clear();
    assert!(committed.adopt(&no_vh, "x").is_err());
}
