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
            .stderr(std::fs::File::create(&log).expect("log"))
            .spawn()
            .expect("nesypr serve");
        let mut d = Daemon {
            child,
            instance: instance.into(),
            log,
        };
        // Its own word, not a client's connection: right after a SIGKILL the dead daemon's
        // server may still be listed until its node is removed.
        let t0 = Instant::now();
        while !d.log_text().contains(": serving") {
            if let Ok(Some(status)) = d.child.try_wait() {
                panic!(
                    "the daemon exited ({status}) before serving:\n{}",
                    d.log_text()
                );
            }
            assert!(t0.elapsed() < TIMEOUT, "not serving:\n{}", d.log_text());
            std::thread::sleep(Duration::from_millis(50));
        }
        d.client();
        d
    }

    fn client(&self) -> Client {
        Client::connect_wait(&self.instance, TIMEOUT)
            .unwrap_or_else(|e| panic!("the daemon does not serve: {e}\n{}", self.log_text()))
    }

    fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    fn signal(&self, sig: &str) {
        let ok = Command::new("kill")
            .args([format!("-{sig}"), self.child.id().to_string()])
            .status()
            .expect("kill")
            .success();
        assert!(ok, "kill -{sig}");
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

/// A child client process running `role` against `instance`.
fn spawn(
    role: &str,
    instance: &str,
    count: usize,
) -> (Child, BufReader<std::process::ChildStdout>) {
    spawn_with(role, instance, count, 1)
}

fn spawn_with(
    role: &str,
    instance: &str,
    count: usize,
    plan_every: usize,
) -> (Child, BufReader<std::process::ChildStdout>) {
    let mut child = Command::new(std::env::current_exe().expect("exe"))
        .args(["child_role", "--exact", "--nocapture", "--test-threads=1"])
        .env(ROLE, role)
        .env(INSTANCE, instance)
        .env(COUNT, count.to_string())
        .env(PLAN_EVERY, plan_every.to_string())
        .stdout(Stdio::piped())
        .spawn()
        .expect("spawn");
    let out = BufReader::new(child.stdout.take().expect("stdout"));
    (child, out)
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

    d.signal("TERM");
    let mut d = d;
    let status = d.child.wait().expect("wait");
    assert!(
        status.success(),
        "SIGTERM ends the daemon cleanly: {status:?}\n{}",
        d.log_text()
    );
    let log = d.log_text();
    assert!(
        log.contains("SIGTERM or SIGINT: stopping") && log.contains("stopped"),
        "{log}"
    );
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
    let log = d.log_text();
    let seq = log
        .lines()
        .find_map(|l| {
            l.split("bank_seq=")
                .nth(1)?
                .split_whitespace()
                .next()?
                .parse::<u64>()
                .ok()
        })
        .unwrap_or_else(|| panic!("the daemon logs its banks' event number:\n{log}"));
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
    d.signal("TERM");
    let mut d = d;
    assert!(d.child.wait().expect("wait").success(), "{}", d.log_text());
    drop(d);
    let d = Daemon::start(dir.path(), &instance, extra);
    let log = d.log_text();
    let seq: u64 = log
        .lines()
        .find_map(|l| {
            l.split("bank_seq=")
                .nth(1)?
                .split_whitespace()
                .next()?
                .parse()
                .ok()
        })
        .expect("bank_seq");
    assert_eq!(
        seq,
        *all.last().expect("acks"),
        "every acknowledged update is on disk"
    );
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
