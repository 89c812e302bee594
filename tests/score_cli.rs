//! `nesypr score` on the committed minecraft bundle and the real GGUF: runtimes planning at
//! once (`--parallel`) give the same per-problem plans and the same figures as one runtime,
//! and `--resume` completes a run cut short from its lines.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

/// The figures table and the per-problem JSON lines (by problem) of one `nesypr score` run
/// with `args`.
fn score(args: &[&str], jsonl: &Path) -> (String, BTreeMap<String, serde_json::Value>) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let out = Command::new(env!("CARGO_BIN_EXE_nesypr"))
        .args([
            "score",
            "--limit",
            "3",
            "--max-tokens",
            "24",
            "--threads",
            "1",
        ])
        .args(args)
        .arg("--bundle")
        .arg(root.join("models/minecraft"))
        .arg("--jsonl")
        .arg(jsonl)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let lines = std::fs::read_to_string(jsonl)
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            (v["problem"].as_str().unwrap().to_string(), v)
        })
        .collect();
    (stdout, lines)
}

#[test]
fn parallel_runtimes_score_as_one_does() {
    let tmp = tempfile::tempdir().unwrap();
    let (table1, one) = score(&[], &tmp.path().join("one.jsonl"));
    let (table3, three) = score(&["--parallel", "3"], &tmp.path().join("three.jsonl"));
    assert_eq!(one.len(), 3, "{one:?}");
    assert_eq!(one, three);
    assert_eq!(table1, table3);
    assert!(table1.contains("| minecraft_test | 3 |"), "{table1}");
}

#[test]
fn resume_keeps_the_earlier_lines_and_plans_the_rest() {
    let tmp = tempfile::tempdir().unwrap();
    let (table, all) = score(&[], &tmp.path().join("all.jsonl"));
    // The first problem's line, with a plan that failed: a resumed run must take it as it
    // is (not plan that problem again) and plan the two others.
    let mut first = all.values().next().unwrap().clone();
    first["success"] = false.into();
    let cut = tmp.path().join("cut.jsonl");
    std::fs::write(&cut, format!("{first}\n")).unwrap();
    let (resumed, lines) = score(&["--resume"], &cut);
    let text = std::fs::read_to_string(&cut).unwrap();
    assert_eq!(text.lines().count(), 3, "{text}");
    assert_eq!(lines.values().next(), Some(&first));
    assert_eq!(
        lines.values().skip(1).collect::<Vec<_>>(),
        all.values().skip(1).collect::<Vec<_>>()
    );
    assert_eq!(all.values().next().unwrap()["success"], true, "{table}");
    assert_ne!(resumed, table, "the doctored line was planned again");
}
