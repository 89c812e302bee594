//! `nesypr serve` with real processes: the daemon binary on the trained bundle
//! models/minecraft, clients in this process and in child processes (this test binary re-run
//! with NESYPR_IPC_ROLE set), real PDDL problems from the assets. Bad requests, a full queue,
//! a client killed mid-request, SIGKILL and restart of the daemon, SIGTERM, and a soak of
//! concurrent clients (the 10,000-request soak is `bench/ipc`, recorded in
//! bench/results/ipc.md).

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use nesypr::ipc::payload::INIT_MAX;
use nesypr::ipc::{AckStatus, Client, IpcError, Status, Task};
use nesypr::pddl::{Domain, Problem};

const ROLE: &str = "NESYPR_IPC_ROLE";
const INSTANCE: &str = "NESYPR_IPC_INSTANCE";
const COUNT: &str = "NESYPR_IPC_COUNT";
const PLAN_EVERY: &str = "NESYPR_IPC_PLAN_EVERY";
const TIMEOUT: Duration = Duration::from_secs(300);

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn unique(tag: &str) -> String {
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0);
    format!("t{tag}{}x{t}", std::process::id())
}

/// A minecraft test problem as a request carries it.
fn task(n: usize) -> Task {
    let d =
        Domain::from_file(&nesypr::assets::dir().join("pddlgym/minecraft.pddl")).expect("domain");
    let path = nesypr::assets::dir().join(format!("pddlgym/minecraft_test/test_problem{n}.pddl"));
    Task::of(&Problem::from_file(&path, &d).expect("problem"))
}

/// The cheapest real task: two squares, move to the other one. Its prompt is a few dozen
/// tokens, so that soaks measure the daemon rather than the model.
fn tiny() -> Task {
    Task {
        domain: "minecraft".into(),
        objects: "agent - agent\nloc-0-0 - static\nloc-0-1 - static".into(),
        init: "(agentat loc-0-0)\n(handsfree agent)\n(move loc-0-0)\n(move loc-0-1)".into(),
        goal: "(agentat loc-0-1)".into(),
    }
}

/// A running `nesypr serve`, killed when dropped.
struct Daemon {
    child: Child,
    instance: String,
    log: PathBuf,
}

impl Daemon {
    /// Starts the daemon on `dir` (its config and banks live there) and waits until it
    /// serves.
    fn start(dir: &Path, instance: &str, extra: &str) -> Daemon {
        let mut d = Daemon::spawn(dir, instance, extra);
        d.wait_serving();
        d.client();
        d
    }

    /// Starts the daemon on `dir`, in `dir` (iceoryx2 reads `config/iceoryx2.toml` there if
    /// there is one), without waiting.
    fn spawn(dir: &Path, instance: &str, extra: &str) -> Daemon {
        let cfg = dir.join("serve.toml");
        std::fs::write(
            &cfg,
            format!(
                "instance = \"{instance}\"\nbundles = [\"{}\"]\nbanks_dir = \"banks\"\nthreads = 1\ncleanup_interval_s = 1\n{extra}\n",
                root().join("models/minecraft").display()
            ),
        )
        .expect("config");
        let n = std::fs::read_dir(dir).map(|d| d.count()).unwrap_or(0);
        let log = dir.join(format!("serve{n}.log"));
        let child = Command::new(env!("CARGO_BIN_EXE_nesypr"))
            .args(["serve", "--config"])
            .arg(&cfg)
            .env("RUST_LOG", "nesypr=debug")
            .current_dir(dir)
            .stderr(std::fs::File::create(&log).expect("log"))
            .spawn()
            .expect("nesypr serve");
        Daemon {
            child,
            instance: instance.into(),
            log,
        }
    }

    /// Waits until the daemon says it serves: its own word, not a client's connection (right
    /// after a SIGKILL the dead daemon's server may still be listed until its node is
    /// removed).
    fn wait_serving(&mut self) {
        let t0 = Instant::now();
        while !self.log_text().contains(": serving") {
            if let Ok(Some(status)) = self.child.try_wait() {
                panic!(
                    "the daemon exited ({status}) before serving:\n{}",
                    self.log_text()
                );
            }
            assert!(t0.elapsed() < TIMEOUT, "not serving:\n{}", self.log_text());
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    fn client(&self) -> Client {
        Client::connect_wait(&self.instance, TIMEOUT)
            .unwrap_or_else(|e| panic!("the daemon does not serve: {e}\n{}", self.log_text()))
    }

    fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    fn signal(&self, sig: &str) {
        signal(&self.child, sig);
    }

    /// SIGTERM, and a clean exit: its node and ports leave with it (a test in an iceoryx2
    /// prefix of its own has nobody else to remove them).
    fn stop(&mut self) {
        self.stop_with("TERM");
    }

    /// `sig` (TERM or INT), a clean exit (status 0), and the daemon's word for it.
    fn stop_with(&mut self, sig: &str) {
        self.signal(sig);
        let status = self.child.wait().expect("wait");
        let log = self.log_text();
        assert!(status.success(), "exit after SIG{sig}: {status}\n{log}");
        assert!(
            log.contains("SIGTERM or SIGINT: stopping") && log.contains("stopped"),
            "{log}"
        );
    }

    /// The banks' event number the daemon logged at start.
    fn bank_seq(&self) -> u64 {
        let log = self.log_text();
        log.lines()
            .find_map(|l| {
                l.split("bank_seq=")
                    .nth(1)?
                    .split_whitespace()
                    .next()?
                    .parse()
                    .ok()
            })
            .unwrap_or_else(|| panic!("the daemon logs its banks' event number:\n{log}"))
    }

    fn rss_kib(&self) -> u64 {
        let s =
            std::fs::read_to_string(format!("/proc/{}/status", self.child.id())).expect("status");
        s.lines()
            .find_map(|l| l.strip_prefix("VmRSS:"))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
            .expect("VmRSS")
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn signal(child: &Child, sig: &str) {
    let ok = Command::new("kill")
        .args([format!("-{sig}"), child.id().to_string()])
        .status()
        .expect("kill")
        .success();
    assert!(ok, "kill -{sig}");
}

/// Waits until every thread of `child` is stopped: `kill -STOP` returns once the signal is
/// sent, while the process may run on another core a little longer (seen under load).
fn wait_stopped(child: &Child) {
    let state = |stat: String| {
        stat.rsplit_once(')')
            .is_some_and(|(_, rest)| rest.trim_start().starts_with(['T', 't']))
    };
    let stopped = || {
        std::fs::read_dir(format!("/proc/{}/task", child.id())).is_ok_and(|tasks| {
            tasks
                .flatten()
                .all(|t| std::fs::read_to_string(t.path().join("stat")).is_ok_and(state))
        })
    };
    let t0 = Instant::now();
    while !stopped() {
        assert!(t0.elapsed() < TIMEOUT, "the process does not stop");
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// This test binary as the child process `role` against `instance`.
fn child(role: &str, instance: &str) -> Command {
    let mut cmd = Command::new(std::env::current_exe().expect("exe"));
    cmd.args(["child_role", "--exact", "--nocapture", "--test-threads=1"])
        .env(ROLE, role)
        .env(INSTANCE, instance)
        .stdout(Stdio::piped());
    cmd
}

type Out = BufReader<std::process::ChildStdout>;

fn started(cmd: &mut Command) -> (Child, Out) {
    let mut child = cmd.spawn().expect("spawn");
    let out = BufReader::new(child.stdout.take().expect("stdout"));
    (child, out)
}

/// Reads `out` up to a line `want`.
fn wait_line(out: &mut Out, want: &str) {
    let mut line = String::new();
    loop {
        line.clear();
        assert!(
            out.read_line(&mut line).expect("read") > 0,
            "the child ended before `{want}`"
        );
        if line.trim_end() == want {
            return;
        }
    }
}

/// A child client process running `role` against `instance`.
fn spawn(role: &str, instance: &str, count: usize) -> (Child, Out) {
    spawn_with(role, instance, count, 1)
}

fn spawn_with(role: &str, instance: &str, count: usize, plan_every: usize) -> (Child, Out) {
    started(
        child(role, instance)
            .env(COUNT, count.to_string())
            .env(PLAN_EVERY, plan_every.to_string()),
    )
}

/// Plans until answered, across daemon restarts: what a perception process does.
fn plan_retrying(client: &Client, id: u64, task: &Task) -> nesypr::ipc::Reply {
    loop {
        match client.plan(id, task, Duration::from_secs(20)) {
            Ok(r) => return r,
            Err(IpcError::Timeout(_) | IpcError::Disconnected | IpcError::NoDaemon(_)) => {
                std::thread::sleep(Duration::from_millis(100))
            }
            Err(e) => panic!("plan: {e}"),
        }
    }
}

/// The child processes: nothing unless re-run with NESYPR_IPC_ROLE.
#[test]
fn child_role() {
    let (Ok(role), Ok(instance)) = (std::env::var(ROLE), std::env::var(INSTANCE)) else {
        return;
    };
    let count: usize = std::env::var(COUNT)
        .ok()
        .and_then(|c| c.parse().ok())
        .unwrap_or(1);
    // libtest has written `test child_role ... ` without a newline: end that line, so that
    // every line of ours starts with its tag.
    println!();
    match role.as_str() {
        "stand-in-daemon" => return stand_in_daemon(&instance),
        "remover" => return remove_dead_nodes(),
        _ => {}
    }
    let mut client = Client::connect_wait(&instance, TIMEOUT).expect("connect");
    let t = tiny();
    match role.as_str() {
        // Sends a request and waits for its answer: the test kills it meanwhile.
        "hang" => {
            let id = client.new_task_id();
            println!("sending");
            let r = client.plan(id, &t, TIMEOUT);
            println!("answered {r:?}");
        }
        // `count` requests in a row, every PLAN_EVERY-th planned, the others refused by
        // turns as unknown-domain and malformed; each reported as `reply SENT GOT STATUS`.
        "stream" => {
            let every: usize = std::env::var(PLAN_EVERY)
                .ok()
                .and_then(|c| c.parse().ok())
                .unwrap_or(1);
            for k in 0..count {
                let mut task = t.clone();
                if !k.is_multiple_of(every) {
                    if k.is_multiple_of(2) {
                        task.domain = "sokoban".into();
                    } else {
                        task.init.push_str("\n(agentat nowhere)");
                    }
                }
                let id = client.new_task_id();
                let r = client.plan(id, &task, TIMEOUT).expect("answer");
                println!("reply {} {} {:?}", id, r.task_id, r.status);
            }
        }
        // Plans and feeds back, surviving daemon restarts; `ack SEQ` after each
        // acknowledged update.
        "learn" => {
            for i in 0..count {
                let id = client.new_task_id();
                let r = plan_retrying(&client, id, &t);
                if r.status != Status::Planned {
                    continue;
                }
                match client.feedback(id, i.is_multiple_of(2), Duration::from_secs(20)) {
                    Ok(a) if a.status == AckStatus::Applied => println!("ack {}", a.seq),
                    Ok(a) => println!("not applied {:?}", a.status),
                    Err(e) => println!("feedback lost: {e}"),
                }
            }
            println!("done");
        }
        r => panic!("unknown role {r}"),
    }
}

#[test]
fn bad_requests_get_errors_a_full_queue_answers_busy_and_a_dead_client_is_survived() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = Daemon::start(dir.path(), &unique("err"), "queue = 1\nmax_plan_tokens = 8");
    let mut c = d.client();
    let good = task(0);
    let ask = |c: &Client, id: u64, t: &Task| c.plan(id, t, TIMEOUT).expect("answer");

    let r = ask(&c, 1, &good);
    assert_eq!(r.status, Status::Planned, "{}", r.text);
    assert_eq!(r.task_id, 1);
    assert!(r.tokens_out > 0 && r.handled > Duration::ZERO);
    assert!(r.round_trip >= r.handled);

    let mut bad = good.clone();
    bad.init.push_str("\n(at nothing loc-0-0)");
    let r = ask(&c, 2, &bad);
    assert_eq!(r.status, Status::Malformed);
    assert!(r.text.contains("undeclared object `nothing`"), "{}", r.text);

    let mut bad = good.clone();
    bad.goal = "(and (inventory grass-1)".into();
    let r = ask(&c, 3, &bad);
    assert_eq!(r.status, Status::Malformed);
    assert!(r.text.contains("`(` left open"), "{}", r.text);

    let mut bad = good.clone();
    bad.domain = "sokoban".into();
    let r = ask(&c, 4, &bad);
    assert_eq!(r.status, Status::UnknownDomain);
    assert!(r.text.contains("serves: minecraft"), "{}", r.text);

    // A length field past its array (a client that writes the payload itself).
    let r = c
        .request_with(
            |p| -> Result<(), IpcError> {
                p.task_id = 5;
                p.init_len = INIT_MAX as u32 + 1;
                Ok(())
            },
            TIMEOUT,
        )
        .expect("answer");
    assert_eq!(r.status, Status::Oversized);
    assert!(r.text.contains(":init length 12289 exceeds"), "{}", r.text);
    let r = c
        .request_with(
            |p| -> Result<(), IpcError> {
                p.fill(6, "minecraft", "", "", "")?;
                p.objects[0] = 0xc3;
                p.objects_len = 1;
                Ok(())
            },
            TIMEOUT,
        )
        .expect("answer");
    assert_eq!(r.status, Status::Malformed);
    assert!(r.text.contains("not UTF-8"), "{}", r.text);
    // The client refuses what cannot fit before sending.
    let mut huge = good.clone();
    huge.init = "(handsfree agent)\n".repeat(INIT_MAX / 10);
    assert!(matches!(
        c.plan(7, &huge, TIMEOUT),
        Err(IpcError::TooLong(_))
    ));

    // Queue of 1: one request planning, one waiting, the third is answered Busy at once.
    let instance = d.instance.clone();
    let first = {
        let (instance, t) = (instance.clone(), good.clone());
        std::thread::spawn(move || Client::connect(&instance).expect("c").plan(10, &t, TIMEOUT))
    };
    std::thread::sleep(Duration::from_millis(300));
    let rest: Vec<_> = (11..13)
        .map(|id| {
            let (instance, t) = (instance.clone(), good.clone());
            std::thread::spawn(move || Client::connect(&instance).expect("c").plan(id, &t, TIMEOUT))
        })
        .collect();
    let mut statuses = vec![first.join().expect("thread").expect("answer")];
    statuses.extend(
        rest.into_iter()
            .map(|h| h.join().expect("thread").expect("answer")),
    );
    let busy: Vec<_> = statuses
        .iter()
        .filter(|r| r.status == Status::Busy)
        .collect();
    let planned = statuses
        .iter()
        .filter(|r| r.status == Status::Planned)
        .count();
    assert_eq!((busy.len(), planned), (1, 2), "{statuses:?}");
    assert!(
        busy[0].round_trip < statuses[0].handled,
        "busy is answered without waiting for the plan ({:?} vs {:?})",
        busy[0].round_trip,
        statuses[0].handled
    );

    // A client killed while its request is planned; the daemon keeps serving.
    let (mut hang, mut out) = spawn("hang", &d.instance, 1);
    let mut line = String::new();
    while out.read_line(&mut line).expect("read") > 0 && !line.contains("sending") {
        line.clear();
    }
    std::thread::sleep(Duration::from_millis(200));
    hang.kill().expect("kill");
    hang.wait().expect("reap");
    let id = c.new_task_id();
    let r = ask(&c, id, &tiny());
    assert_eq!(r.status, Status::Planned);
    assert_eq!(r.task_id, id);

    // More clients than iceoryx2's per-service defaults admit (8 subscribers).
    let many: Vec<Client> = (0..12).map(|_| d.client()).collect();
    for (i, m) in many.iter().enumerate() {
        let r = m.plan(100 + i as u64, &bad, TIMEOUT).expect("answer");
        assert_eq!(r.status, Status::UnknownDomain);
    }
    drop(many);

    // SIGTERM ends the daemon cleanly.
    let mut d = d;
    d.stop();
    let log = d.log_text();
    assert!(
        !log.contains('\u{1b}'),
        "a log that is not a terminal has no colour codes:\n{log}"
    );
}

#[test]
fn sigkill_and_restart_keep_every_acknowledged_update_and_clients_carry_on() {
    let dir = tempfile::tempdir().expect("tempdir");
    let instance = unique("kill");
    let extra = "max_plan_tokens = 1";
    let d = Daemon::start(dir.path(), &instance, extra);
    let (mut learner, out) = spawn("learn", &instance, 8);
    let lines = std::sync::Arc::new(std::sync::Mutex::new(Vec::<String>::new()));
    let reader = {
        let lines = lines.clone();
        std::thread::spawn(move || {
            for l in out.lines().map_while(Result::ok) {
                lines.lock().expect("lines").push(l);
            }
        })
    };
    let acks = |lines: &[String]| lines.iter().filter(|l| l.starts_with("ack ")).count();
    let t0 = Instant::now();
    while acks(&lines.lock().expect("lines")) < 3 {
        assert!(
            t0.elapsed() < TIMEOUT,
            "no acknowledgements: {:?}",
            lines.lock().expect("l")
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    d.signal("KILL");
    drop(d);
    let acked_before: Vec<u64> = lines
        .lock()
        .expect("lines")
        .iter()
        .filter_map(|l| l.strip_prefix("ack ")?.parse().ok())
        .collect();
    let last = *acked_before.iter().max().expect("acks");

    // The restarted daemon holds every acknowledged update; the same client carries on.
    let d = Daemon::start(dir.path(), &instance, extra);
    let seq = d.bank_seq();
    assert!(
        seq == last || seq == last + 1,
        "after SIGKILL the banks are at event {seq}, acknowledged up to {last} (one more may have been in flight)"
    );
    let status = learner.wait().expect("learner");
    reader.join().expect("reader");
    assert!(status.success());
    let lines = lines.lock().expect("lines").clone();
    assert!(lines.iter().any(|l| l == "done"), "{lines:?}");
    let all: Vec<u64> = lines
        .iter()
        .filter_map(|l| l.strip_prefix("ack ")?.parse().ok())
        .collect();
    assert!(
        all.len() > acked_before.len(),
        "the client carried on after the restart: {lines:?}"
    );
    assert!(
        all.windows(2).all(|w| w[0] < w[1]),
        "acknowledged events increase: {all:?}"
    );

    // SIGTERM: queued feedback applied, banks closed, exit 0; a third start sees them all.
    let mut d = d;
    d.stop();
    drop(d);
    let d = Daemon::start(dir.path(), &instance, extra);
    assert_eq!(
        d.bank_seq(),
        *all.last().expect("acks"),
        "every acknowledged update is on disk"
    );
}

/// `nesypr client`, the stand-in perception and executor process, against a real daemon: a
/// test problem planned, its plan printed, simulated and fed back, the feedback applied.
/// Then SIGINT (Ctrl-C on a daemon run by hand) stops the daemon as SIGTERM does: exit 0,
/// banks closed with the acknowledged update on disk, which the next start reads back.
#[test]
fn nesypr_client_plans_and_feeds_back_and_sigint_stops_the_daemon_cleanly() {
    let dir = tempfile::tempdir().expect("tempdir");
    let instance = unique("cli");
    let mut d = Daemon::start(dir.path(), &instance, "");
    assert_eq!(d.bank_seq(), 0, "a fresh bank");
    let problem = nesypr::assets::dir().join("pddlgym/minecraft_test/test_problem0.pddl");
    let out = Command::new(env!("CARGO_BIN_EXE_nesypr"))
        .args(["client", "--instance", &instance, "--feedback", "--domain"])
        .arg(nesypr::assets::dir().join("pddlgym/minecraft.pddl"))
        .arg(&problem)
        .output()
        .expect("nesypr client");
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(out.status.success(), "{}\n{stdout}\n{stderr}", out.status);
    assert!(
        stdout.starts_with(&format!("{}: Planned,", problem.display())),
        "{stdout}"
    );
    let actions = stdout
        .lines()
        .filter(|l| l.starts_with("  ") && !l.starts_with("  executed"))
        .count();
    assert!(
        actions > 0,
        "the plan is printed, one action a line:\n{stdout}"
    );
    assert!(stdout.contains("; feedback Applied"), "{stdout}");
    assert!(
        stderr.contains("1 sent, 1 planned, ") && stderr.contains(" 1 acknowledged"),
        "{stderr}"
    );

    d.stop_with("INT");
    assert!(
        d.log_text().contains("feedback_applied: 1"),
        "{}",
        d.log_text()
    );
    drop(d);
    let mut d = Daemon::start(dir.path(), &instance, "");
    assert_eq!(d.bank_seq(), 1, "the acknowledged update survived SIGINT");
    d.stop();
}

/// The soak of the issue at test size (the 10,000-request run is `bench/ipc`, recorded in
/// bench/results/ipc.md): 4 client processes at once, each 60 requests of which 2 are planned
/// and the rest refused; every request gets exactly one answer, its own.
#[test]
fn concurrent_clients_get_exactly_one_answer_each_and_memory_stays_flat() {
    const CLIENTS: usize = 4;
    const EACH: usize = 60;
    const PLAN_EVERY: usize = 30;
    let dir = tempfile::tempdir().expect("tempdir");
    let d = Daemon::start(
        dir.path(),
        &unique("soak"),
        "queue = 4\nrequests_per_client = 1\nmax_plan_tokens = 1",
    );
    // Warm: the first plans allocate the runtime's per-request buffers.
    let c = d.client();
    for id in 1..=2 {
        let r = c.plan(id, &tiny(), TIMEOUT).expect("plan");
        assert_eq!(r.status, Status::Planned, "{}", r.text);
    }
    let rss_before = d.rss_kib();
    let kids: Vec<_> = (0..CLIENTS)
        .map(|_| spawn_with("stream", &d.instance, EACH, PLAN_EVERY))
        .collect();
    let mut answered = std::collections::HashSet::new();
    let mut planned = 0;
    for (mut child, out) in kids {
        for l in out.lines().map_while(Result::ok) {
            let Some(rest) = l.strip_prefix("reply ") else {
                continue;
            };
            let f: Vec<&str> = rest.split_whitespace().collect();
            assert_eq!(f.len(), 3, "{l}");
            assert_eq!(f[0], f[1], "the answer is to the request sent");
            assert!(
                ["Planned", "UnknownDomain", "Malformed"].contains(&f[2]),
                "{l}"
            );
            planned += usize::from(f[2] == "Planned");
            assert!(answered.insert(f[0].to_string()), "duplicate answer {l}");
        }
        assert!(child.wait().expect("child").success());
    }
    assert_eq!(answered.len(), CLIENTS * EACH, "one answer per request");
    assert_eq!(planned, CLIENTS * EACH / PLAN_EVERY);
    let rss_after = d.rss_kib();
    let growth = rss_after as f64 / rss_before as f64 - 1.0;
    assert!(
        growth.abs() < 0.05,
        "resident memory {rss_before} kB → {rss_after} kB ({:+.1} %)",
        growth * 100.0
    );
}

// Start-up beside a dead or live predecessor (docs/ipc.md, The daemon). These tests run the
// daemon and its fellow processes in a folder whose `config/iceoryx2.toml` gives them an
// iceoryx2 prefix of their own: no other test's process sees (or removes) their nodes.

type Ts = iceoryx2::prelude::ipc_threadsafe::Service;

/// Services the stand-in daemon holds beside the instance's: removing its node then takes a
/// while, long enough to stop the process that removes it half-way.
const PADDING: usize = 400;

/// What a SIGKILLed daemon leaves, slow to remove: a node of the daemon's name with the
/// instance's services (the daemon's default limits) and a plan server, plus `PADDING`
/// services of its own. Prints `ready`, then waits to be killed.
fn stand_in_daemon(instance: &str) {
    use iceoryx2::prelude::{NodeBuilder, NodeName, ServiceName};
    use nesypr::ipc::services::{Limits, Services, quiet_iceoryx2};
    quiet_iceoryx2();
    let name = nesypr::ipc::daemon::node_name(instance);
    let node = NodeBuilder::new()
        .name(&NodeName::new(&name).expect("node name"))
        .create::<Ts>()
        .expect("node");
    let limits = Limits {
        max_clients: 16,
        requests_per_client: 2,
    };
    let svc = Services::create(&node, instance, limits).expect("services");
    let _server = svc.plan.server_builder().create().expect("server");
    let _padding: Vec<_> = (0..PADDING)
        .map(|i| {
            node.service_builder(&ServiceName::new(&format!("{instance}/pad/{i}")).expect("name"))
                .event()
                .create()
                .expect("padding service")
        })
        .collect();
    println!("ready");
    std::thread::sleep(Duration::from_secs(600));
}

/// Removes the stale resources of every dead node, as any iceoryx2 process does when it
/// creates a node (here waiting for whoever else removes one); prints `removed` when done.
fn remove_dead_nodes() {
    use iceoryx2::prelude::{CallbackProgression, Config, Node, NodeState};
    nesypr::ipc::services::quiet_iceoryx2();
    println!("removing");
    Node::<Ts>::list(Config::global_config(), |state| {
        if let NodeState::Dead(d) = state {
            d.blocking_remove_stale_resources(Duration::from_secs(600))
                .expect("remove a dead node");
        }
        CallbackProgression::Continue
    })
    .expect("list the nodes");
    println!("removed");
}

/// A folder whose processes use the iceoryx2 prefix `prefix`, and the config of an observer
/// there that never removes dead nodes by itself.
fn isolated(prefix: &str) -> (tempfile::TempDir, iceoryx2::prelude::Config) {
    let dir = tempfile::tempdir().expect("tempdir");
    std::fs::create_dir(dir.path().join("config")).expect("config dir");
    std::fs::write(
        dir.path().join("config/iceoryx2.toml"),
        format!("[global]\nprefix = \"{prefix}\"\n"),
    )
    .expect("iceoryx2 config");
    use iceoryx2::prelude::SemanticString;
    let mut c = iceoryx2::prelude::Config::default();
    c.global.prefix = iceoryx2::prelude::FileName::new(prefix.as_bytes()).expect("prefix");
    c.global.node.cleanup_dead_nodes_on_creation = false;
    c.global.node.cleanup_dead_nodes_on_destruction = false;
    c.global.service.cleanup_dead_nodes_on_open = false;
    (dir, c)
}

fn observer(cfg: &iceoryx2::prelude::Config) -> iceoryx2::prelude::Node<Ts> {
    iceoryx2::prelude::NodeBuilder::new()
        .config(cfg)
        .create::<Ts>()
        .expect("observer node")
}

/// How many of the stand-in's padding services are left.
fn padding_left(cfg: &iceoryx2::prelude::Config, instance: &str) -> usize {
    use iceoryx2::service::Service;
    let pad = format!("{instance}/pad/");
    let mut n = 0;
    Ts::list(cfg, |s| {
        n += usize::from(s.static_details.name().as_str().starts_with(&pad));
        iceoryx2::prelude::CallbackProgression::Continue
    })
    .expect("list the services");
    n
}

/// The servers the instance's plan service lists (none when the service is gone).
fn plan_servers(cfg: &iceoryx2::prelude::Config, instance: &str) -> usize {
    use iceoryx2::service::builder::request_response::RequestResponseOpenError;
    use iceoryx2::service::port_factory::PortFactory;
    use nesypr::ipc::payload::{PlanRequest, PlanResponse};
    let name = iceoryx2::prelude::ServiceName::new(&format!("{instance}/plan")).expect("name");
    match observer(cfg)
        .service_builder(&name)
        .request_response::<PlanRequest, PlanResponse>()
        .open()
    {
        Ok(plan) => plan.dynamic_config().number_of_servers(),
        Err(RequestResponseOpenError::DoesNotExist) => 0,
        Err(e) => panic!("the plan service: {e:?}"),
    }
}

/// A child process killed and reaped when dropped, also when a test fails half-way (a
/// stopped remover or a sleeping stand-in would otherwise outlive the test).
struct Reaped(Child);

impl Drop for Reaped {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A SIGKILLed stand-in daemon in `dir`, and a process removing its node, stopped (SIGSTOP)
/// half-way: it holds the node's cleaner lock until it is continued. Checks on the way that
/// a live stand-in makes the daemon refuse to start.
fn dead_daemon_being_removed(
    dir: &Path,
    cfg: &iceoryx2::prelude::Config,
    instance: &str,
) -> (Reaped, Out) {
    let (stand_in, mut out) = started(child("stand-in-daemon", instance).current_dir(dir));
    let mut stand_in = Reaped(stand_in);
    wait_line(&mut out, "ready");

    // Alive, it serves the instance: a daemon refuses to start beside it, before loading.
    let mut second = Daemon::spawn(dir, instance, "");
    let status = second.child.wait().expect("wait");
    assert!(
        !status.success()
            && second
                .log_text()
                .contains("already served by a running daemon"),
        "a second daemon of the instance refuses to start ({status}):\n{}",
        second.log_text()
    );

    stand_in.0.kill().expect("SIGKILL the stand-in");
    stand_in.0.wait().expect("reap");
    assert_eq!(padding_left(cfg, instance), PADDING, "nothing removed yet");
    let (remover, mut out) = started(child("remover", instance).current_dir(dir));
    let remover = Reaped(remover);
    wait_line(&mut out, "removing");
    let t0 = Instant::now();
    while padding_left(cfg, instance) == PADDING {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "the remover does not remove"
        );
        std::thread::sleep(Duration::from_millis(1));
    }
    signal(&remover.0, "STOP");
    wait_stopped(&remover.0);
    let left = padding_left(cfg, instance);
    assert!(
        left > 0,
        "the remover was stopped half-way (raise PADDING if this machine is faster)"
    );
    std::thread::sleep(Duration::from_millis(100));
    assert_eq!(padding_left(cfg, instance), left, "the remover is stopped");
    // iceoryx2's own sweep, at every node creation, gives up on a node being removed.
    let c = observer(cfg).try_cleanup_dead_nodes();
    assert_eq!(
        (c.cleanups, c.failed_cleanups),
        (0, 1),
        "try_cleanup_dead_nodes skips the node another process is removing"
    );
    (remover, out)
}

/// Session 1's restart failure: right after a SIGKILL another process (a client) was removing
/// the dead daemon's node when the new daemon started, and iceoryx2's sweep skips such a node
/// (`dead_nodes_removed=0 failed=1`), so the new daemon found the dead one's server and never
/// served. Start-up now waits for that removal (`blocking_remove_stale_resources`, up to 5 s).
#[test]
fn startup_waits_while_another_process_removes_the_dead_daemon() {
    let (dir, cfg) = isolated(&format!("nsyw{}_", std::process::id()));
    let instance = unique("wait");
    let (remover, mut out) = dead_daemon_being_removed(dir.path(), &cfg, &instance);

    let mut d = Daemon::spawn(dir.path(), &instance, "max_plan_tokens = 1");
    // It sweeps right after creating its node: wait for the node, then a little longer.
    let name = nesypr::ipc::daemon::node_name(&instance);
    let t0 = Instant::now();
    while !live_node(&cfg, &name) {
        assert!(t0.elapsed() < TIMEOUT, "no daemon node:\n{}", d.log_text());
        std::thread::sleep(Duration::from_millis(10));
    }
    std::thread::sleep(Duration::from_millis(500));
    assert!(
        !d.log_text().contains(": starting"),
        "the start-up waits while the dead daemon's node is being removed:\n{}",
        d.log_text()
    );
    signal(&remover.0, "CONT");
    wait_line(&mut out, "removed");
    d.wait_serving();
    let log = d.log_text();
    assert!(
        log.contains("dead_nodes_removed=1 failed=0"),
        "the start-up counts the dead daemon removed, after waiting:\n{log}"
    );
    assert!(!log.contains("server of no live daemon"), "{log}");
    assert_eq!(
        plan_servers(&cfg, &instance),
        1,
        "only the new daemon serves"
    );
    d.stop();
}

/// When the removal takes longer than start-up waits (5 s; here the remover stays stopped),
/// the daemon says so and serves beside the dead server (the plan service admits 2): a
/// client still gets its answer, and once the removal ends the dead server is gone.
#[test]
fn startup_serves_beside_a_dead_daemon_it_cannot_remove() {
    let (dir, cfg) = isolated(&format!("nsyb{}_", std::process::id()));
    let instance = unique("beside");
    let (remover, mut out) = dead_daemon_being_removed(dir.path(), &cfg, &instance);
    // The stopped remover may already have taken the dead server's port (or the whole plan
    // service) away: it removes a node's ports and services in the order they are listed,
    // which varies with the instance's name. The daemon must warn exactly when the dead
    // server is still listed.
    let dead_listed = plan_servers(&cfg, &instance);
    assert!(dead_listed <= 1, "{dead_listed}");

    let mut d = Daemon::spawn(dir.path(), &instance, "max_plan_tokens = 1");
    d.wait_serving();
    let log = d.log_text();
    assert!(
        log.contains("cannot remove a dead node") && log.contains("dead_nodes_removed=0 failed=1"),
        "{log}"
    );
    assert_eq!(
        log.contains("server of no live daemon"),
        dead_listed == 1,
        "dead server listed: {dead_listed}\n{log}"
    );
    assert_eq!(plan_servers(&cfg, &instance), dead_listed + 1);
    let (client, lines) = started(
        child("stream", &instance)
            .env(COUNT, "1")
            .current_dir(dir.path()),
    );
    let mut client = Reaped(client);
    let replies: Vec<String> = lines
        .lines()
        .map_while(Result::ok)
        .filter(|l| l.starts_with("reply "))
        .collect();
    assert!(client.0.wait().expect("client").success());
    assert_eq!(replies.len(), 1, "{replies:?}");
    assert!(replies[0].ends_with(" Planned"), "{replies:?}");

    signal(&remover.0, "CONT");
    wait_line(&mut out, "removed");
    assert_eq!(plan_servers(&cfg, &instance), 1, "the dead server is gone");
    d.stop();
}

/// Whether a live node named `name` is listed.
fn live_node(cfg: &iceoryx2::prelude::Config, name: &str) -> bool {
    use iceoryx2::node::NodeView;
    use iceoryx2::prelude::{CallbackProgression, Node, NodeState};
    let mut found = false;
    Node::<Ts>::list(cfg, |state| {
        if let NodeState::Alive(v) = state {
            found |= v
                .details()
                .as_ref()
                .is_some_and(|d| d.name().as_str() == name);
        }
        CallbackProgression::Continue
    })
    .expect("list the nodes");
    found
}
