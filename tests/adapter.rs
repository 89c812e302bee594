//! The memory-less baseline (an adapter bundle) in the runtime and `nesypr score`, on the
//! real SmolLM2 GGUF and PDDLGym minecraft: at initialization it plans exactly as the base
//! model does (the adapter adds zero), contrastive planning, bank files and feedback are
//! refused with a clear error, and `nesypr score --bundle` scores it and records the figures;
//! the committed trained adapter (models/minecraft-adapter) solves a problem the base model
//! does not.

use std::ffi::OsStr;
use std::path::Path;
use std::process::Command;

use nesypr::bundle::{self, Manifest};
use nesypr::decode::Ablation;
use nesypr::memory::weights::init;
use nesypr::memory::{MemoryConfig, MemoryWeights};
use nesypr::pddl::{Domain, GroundTask, Problem, parse_plan};
use nesypr::runtime::{Runtime, RuntimeError, RuntimeOptions};

/// An adapter bundle at initialization in `dir`, from the committed minecraft bundle's base
/// and models/minecraft-adapter.toml.
fn adapter_bundle(dir: &Path) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut m = Manifest::read(&root.join("models/minecraft")).expect("models/minecraft");
    let cfg = MemoryConfig::adapter(vec![26, 27, 28, 29], m.base.hidden, 997);
    cfg.check(m.base.blocks).unwrap();
    m.name = "minecraft-adapter".into();
    m.memory = cfg.clone();
    m.metrics.clear();
    m.training.config =
        std::fs::read_to_string(root.join("models/minecraft-adapter.toml")).unwrap();
    let w = MemoryWeights::from_tensors(cfg.clone(), &init(&cfg, 0)).unwrap();
    bundle::save(dir, m, &w).unwrap();
}

/// `nesypr ARGS`, which must succeed: its standard output.
fn nesypr_ok<'a>(args: impl IntoIterator<Item = &'a OsStr>) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_nesypr"))
        .args(args)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

fn greedy() -> RuntimeOptions {
    RuntimeOptions {
        ablation: Ablation::WithoutCp,
        max_plan_tokens: 24,
        ..RuntimeOptions::default()
    }
}

#[test]
fn an_adapter_bundle_plans_greedily_and_refuses_what_needs_memory() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("minecraft-adapter");
    adapter_bundle(&dir);
    let a = nesypr::assets::dir();
    let d = Domain::from_file(&a.join("pddlgym/minecraft.pddl")).unwrap();
    let p = Problem::from_file(&a.join("pddlgym/minecraft_test/test_problem0.pddl"), &d).unwrap();

    // At initialization the adapter adds zero: the base model's plan, token for token.
    let mut rt = Runtime::open(&dir, greedy()).expect("adapter bundle");
    assert!(rt.banks().is_none() && !rt.learns());
    let got = rt.plan(1, &d, &p).expect("plan");
    assert_eq!(got.branches, 1);
    let base = Runtime::open(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("models/minecraft")
            .as_path(),
        RuntimeOptions {
            without_memory: true,
            ..greedy()
        },
    )
    .expect("models/minecraft")
    .plan(1, &d, &p)
    .expect("base plan");
    assert!(got.tokens_out > 0);
    assert_eq!(got.text, base.text);
    let e = rt.feedback(1, true).unwrap_err().to_string();
    assert!(e.contains("adapter bundle"), "{e}");

    // Contrastive planning, a bank file and without-book need the memory.
    for opts in [
        RuntimeOptions::default(),
        RuntimeOptions {
            banks: Some(tmp.path().join("banks.bin")),
            ..greedy()
        },
        RuntimeOptions {
            without_book: true,
            ..greedy()
        },
    ] {
        let e = Runtime::open(&dir, opts).err().expect("refused");
        assert!(matches!(e, RuntimeError::Options(_)), "{e}");
        assert!(e.to_string().contains("without-cp"), "{e}");
    }
}

#[test]
fn nesypr_score_scores_an_adapter_bundle() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("minecraft-adapter");
    adapter_bundle(&dir);
    let args = [
        "score",
        "--limit",
        "1",
        "--max-tokens",
        "16",
        "--record",
        "--bundle",
    ];
    let stdout = nesypr_ok(args.iter().map(OsStr::new).chain([dir.as_os_str()]));
    assert!(stdout.contains("minecraft_test"), "{stdout}");
    let m = Manifest::read(&dir).unwrap();
    assert!(m.memory.is_adapter());
    assert_eq!(m.metrics.get("minecraft_test.problems"), Some(&1.0));
}

#[test]
fn nesypr_eval_runs_the_memoryless_configuration() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("minecraft-adapter");
    adapter_bundle(&dir);
    let out = tmp.path().join("results");
    let o = Command::new(env!("CARGO_BIN_EXE_nesypr"))
        .args(["eval", "--suite", "minecraft", "--config", "memoryless"])
        .args(["--sets", "test", "--limit", "2", "--seeds", "1"])
        .args(["--max-tokens", "16", "--bundle"])
        .arg(&dir)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let json = std::fs::read_to_string(out.join("minecraft/memoryless.json")).unwrap();
    let r: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert_eq!(r["config"], "memoryless");
    // Under another configuration the adapter bundle is refused.
    let o = Command::new(env!("CARGO_BIN_EXE_nesypr"))
        .args(["eval", "--suite", "minecraft", "--config", "without-cp"])
        .args(["--sets", "test", "--limit", "1", "--seeds", "1", "--bundle"])
        .arg(&dir)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--config memoryless only"), "{err}");
}

/// The committed adapter, trained on the GPU (session 12), on our CPU kernels: it plans
/// test_problem9 (move to the grass, pick it, equip it) where the base model without a
/// memory module fails, so the weights in the repository are the trained ones.
#[test]
fn the_committed_adapter_solves_a_problem_the_base_model_does_not() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let a = nesypr::assets::dir();
    let d = Domain::from_file(&a.join("pddlgym/minecraft.pddl")).unwrap();
    let p = Problem::from_file(&a.join("pddlgym/minecraft_test/test_problem9.pddl"), &d).unwrap();
    let task = GroundTask::new(&d, &p).unwrap();
    let solves = |bundle: &str, without_memory: bool| {
        let opts = RuntimeOptions {
            without_memory,
            max_plan_tokens: 48,
            ..greedy()
        };
        let mut rt = Runtime::open(&root.join(bundle), opts).expect(bundle);
        let plan = rt.plan(1, &d, &p).expect("plan");
        // Lines that are no plan (the base model writes code) solve nothing.
        let solved =
            parse_plan(&plan.text, bundle).is_ok_and(|s| task.validate(&s, bundle).valid());
        (solved, plan.text)
    };
    let (adapter, text) = solves("models/minecraft-adapter", false);
    assert!(adapter, "the adapter's plan:\n{text}");
    // `nesypr plan` plans an adapter bundle greedily without being told to.
    let paths = [
        root.join("models/minecraft-adapter"),
        a.join("pddlgym/minecraft.pddl"),
        a.join("pddlgym/minecraft_test/test_problem9.pddl"),
    ];
    let args = ["plan", "--max-tokens", "48", "--bundle"].map(OsStr::new);
    let stdout = nesypr_ok(args.into_iter().chain(paths.iter().map(|p| p.as_os_str())));
    assert!(stdout.contains("; plan valid"), "{stdout}");
    let (base, text) = solves("models/minecraft", true);
    assert!(!base, "the base model's plan:\n{text}");
}
