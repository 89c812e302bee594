//! The Python client (tools/nesypr_client.py, on the PyPI `iceoryx2` package) against the
//! real daemon: same layouts, same services, in target/ipc-venv (`make ipc-venv`, a
//! prerequisite of `make test`).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use nesypr::ipc::{Client, Status, Task};
use nesypr::pddl::{Domain, Problem};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// target/ipc-venv with the PyPI iceoryx2 package of the crate's version: `make ipc-venv`
/// installs it (`make test` does first).
fn venv_python() -> PathBuf {
    let venv = root().join("target/ipc-venv");
    assert!(
        venv.join(".installed").exists(),
        "{} is missing: `make ipc-venv` installs the Python client's iceoryx2 package",
        venv.display()
    );
    venv.join("bin/python")
}

fn problem(n: usize) -> PathBuf {
    nesypr::assets::dir().join(format!("pddlgym/minecraft_test/test_problem{n}.pddl"))
}

/// The first answer the client printed, as JSON.
fn answer(out: &str) -> serde_json::Value {
    let line = out.lines().next().expect("one answer");
    serde_json::from_str(line).unwrap_or_else(|e| panic!("{e}: {line}"))
}

#[test]
fn the_python_client_plans_and_feeds_back_through_the_same_layouts() {
    let python = venv_python();
    let dir = tempfile::tempdir().expect("tempdir");
    let instance = format!("tpy{}", std::process::id());
    let cfg = dir.path().join("serve.toml");
    std::fs::write(
        &cfg,
        format!(
            "instance = \"{instance}\"\nbundles = [\"{}\"]\nbanks_dir = \"banks\"\nthreads = 1\nmax_plan_tokens = 8\n",
            root().join("models/minecraft").display()
        ),
    )
    .expect("config");
    let mut daemon = Command::new(env!("CARGO_BIN_EXE_nesypr"))
        .args(["serve", "--config"])
        .arg(&cfg)
        .stderr(std::fs::File::create(dir.path().join("serve.log")).expect("log"))
        .spawn()
        .expect("nesypr serve");
    let rust = Client::connect_wait(&instance, Duration::from_secs(300)).expect("daemon up");

    // The Rust client's plan of problem 0, before any feedback changes the banks.
    let d = Domain::from_file(&nesypr::assets::dir().join("pddlgym/minecraft.pddl")).expect("d");
    let p = Problem::from_file(&problem(0), &d).expect("problem");
    let from_rust = rust
        .plan(1, &Task::of(&p), Duration::from_secs(300))
        .expect("rust plan");
    assert_eq!(from_rust.status, Status::Planned, "{}", from_rust.text);

    let run = |args: &[&str], files: &[&Path]| {
        let out = Command::new(&python)
            .arg(root().join("tools/nesypr_client.py"))
            .args(["--instance", &instance])
            .args(args)
            .args(files)
            .output()
            .expect("python client");
        assert!(
            out.status.success(),
            "python client: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8(out.stdout).expect("utf-8")
    };
    // Same problem from Python (the sections cut from the file's text): the same plan.
    let a = answer(&run(&[], &[&problem(0)]));
    assert_eq!(a["status"], "Planned", "{a}");
    assert_eq!(
        a["text"],
        from_rust.text.as_str(),
        "Python and Rust get the same plan"
    );

    // Feedback from Python is applied and acknowledged.
    let a = answer(&run(&["--feedback", "success"], &[&problem(1)]));
    assert_eq!(a["status"], "Planned", "{a}");
    assert_eq!(a["ack"], "Applied", "{a}");

    // A malformed problem from Python gets the engine's error.
    let bad = dir.path().join("bad.pddl");
    std::fs::write(
        &bad,
        "(define (problem p) (:domain minecraft) (:objects agent - agent) (:init (handsfree nobody)) (:goal (handsfree agent)))",
    )
    .expect("write");
    let a = answer(&run(&[], &[&bad]));
    assert_eq!(a["status"], "Malformed", "{a}");
    let why = a["text"].as_str().unwrap_or_default();
    assert!(why.contains("undeclared object `nobody`"), "{a}");

    let _ = Command::new("kill")
        .args(["-TERM", &daemon.id().to_string()])
        .status();
    let status = daemon.wait().expect("daemon");
    assert!(status.success(), "{status:?}");
}

/// The Python client's one look at a request in flight reads `is_connected` before `receive`
/// (docs/ipc.md, iceoryx2 behaviour 6): tests/ipc_look.py makes a server process answer and
/// drop the request exactly between `look`'s two reads, and fails if `look` then says the
/// server is gone.
#[test]
fn the_python_client_takes_an_answer_between_its_two_reads() {
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    let out = Command::new(venv_python())
        .arg(root().join("tests/ipc_look.py"))
        .arg(format!("nesypr-test/py-look/{}-{t}", std::process::id()))
        .output()
        .expect("python");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && text.contains("look: waiting, answered, gone"),
        "{}\n{text}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
}
