//! The daemon's IPC cost per request and a soak: a real `nesypr serve` on models/minecraft,
//! clients that wait on events (never poll). The cost of one request is the client's round
//! trip minus the daemon's own handling time (`PlanResponse::handled_ns`, receipt to answer,
//! which holds the planning): what the shared memory, the two wake-ups and, for planned
//! requests, the hand-over between the daemon's threads add.
//!
//! The control: a bare iceoryx2 server (this binary re-run with NESYPR_BENCH_IPC_BARE set)
//! with the daemon's services, payloads and waiting that answers every request at once. Its
//! requests are interleaved with the daemon's, in turns of `TURN`, so that both see the same
//! box: what this machine charges for any iceoryx2 round trip with event-based waiting
//! (after idle, mostly the wake-ups of sleeping processes), against which the daemon's own
//! share is read ("our share": daemon overhead minus bare round trip, at p50). The planned
//! requests have controls of their own: a second bare server that answers each request
//! after `PLAN_LIKE` asleep, so that its client sleeps through the wait as through a plan,
//! and a third that spends `PLAN_LIKE` streaming through a buffer the size of the model's
//! weights, as a plan does (its vCPU busy, the caches and TLB refilled when it answers).
//!
//! `cargo bench --bench ipc -- [--refused N] [--idle N] [--planned N] [--soak N]
//! [--clients N] [--plan-every N] [--threads N] [--conditions] [--out FILE]` (defaults 2000,
//! 50, 20, 10000, 4, 100, and the daemon's runtime on 2 threads):
//! 1. `--refused` unknown-domain requests from one client, back to back, answered by the IPC
//!    thread; then `--idle` more after each pause of 1, 10, 100 and 1000 ms (at 1 s both
//!    processes are asleep, as around a plan); as many to the bare server, interleaved;
//!    with `--conditions` these rows again with every vCPU kept busy by a nice-19 spinner
//!    (no vCPU halts, so what is left after idle is not the halted vCPU's wake-up);
//! 2. `--planned` planned requests (the smallest real task, one plan token) from one client,
//!    which sleeps through the plan and is woken by the planner thread; as many to the
//!    second bare server, interleaved;
//! 3. the soak: `--clients` client processes (this binary re-run with NESYPR_BENCH_IPC
//!    set) send `--soak` requests in all, each of them every `--plan-every`th request a
//!    planned one and the others unknown-domain and malformed ones by turns; every request
//!    must get exactly one answer, to itself; the daemon's resident memory is read before,
//!    every 100 ms during, and after.
//!
//! Prints a Markdown report (machine, commit, load average, figures), also written to
//! `--out`. Results: bench/results/ipc.md.

use std::io::{BufRead, BufReader, Write};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::prelude::{
    BackpressureStrategy, CallbackProgression, NodeBuilder, WaitSetBuilder, ipc_threadsafe,
};
use nesypr::ipc::payload::zero_in_place;
use nesypr::ipc::services::{Limits, RESPONSE_SENT, Services, quiet_iceoryx2};
use nesypr::ipc::{Client, Status, Task};

const TIMEOUT: Duration = Duration::from_secs(600);
/// The pauses before each request of the `--idle` rows, up to as long as a plan (both sides
/// asleep when the request comes, as for a planned one): where the cost of waking up sets in.
const IDLE: [Duration; 4] = [
    Duration::from_millis(1),
    Duration::from_millis(10),
    Duration::from_millis(100),
    Duration::from_millis(1000),
];
/// Set in a soak client process: `INSTANCE FIRST_ID COUNT PLAN_EVERY`.
const ROLE: &str = "NESYPR_BENCH_IPC";
/// Set in a bare server process: `INSTANCE DELAY_MS sleep|work`.
const BARE: &str = "NESYPR_BENCH_IPC_BARE";
/// How long the planned requests' bare server waits before it answers: about a plan of the
/// bench's task on the build box, and past the 100 ms from which the wake-up cost no longer
/// grows (bench/results/ipc.md, session 4).
const PLAN_LIKE: Duration = Duration::from_millis(250);
/// The working control's buffer: about the default GGUF's weights (98 MB), which a plan
/// streams through at every token.
const WORK_BYTES: usize = 96 << 20;
/// Requests to one server before the other's turn: short, so that the daemon and the bare
/// server see the same box conditions, and more than one, so that back-to-back requests
/// find their server awake from the one before, as in a run without the control.
const TURN: usize = 10;

/// The smallest real task: two squares, move to the other one (a prompt of a few dozen
/// tokens, so that the plan costs little beside the IPC).
fn tiny() -> Task {
    Task {
        domain: "minecraft".into(),
        objects: "agent - agent\nloc-0-0 - static\nloc-0-1 - static".into(),
        init: "(agentat loc-0-0)\n(handsfree agent)\n(move loc-0-0)\n(move loc-0-1)".into(),
        goal: "(agentat loc-0-1)".into(),
    }
}

/// The soak's three kinds of request, and the answers each may get.
fn soak_task(k: usize, plan_every: usize) -> (Task, &'static [Status]) {
    let mut t = tiny();
    if k.is_multiple_of(plan_every) {
        // A full queue answers Busy: an answer too.
        (t, &[Status::Planned, Status::Busy])
    } else if k.is_multiple_of(2) {
        t.domain = "sokoban".into();
        (t, &[Status::UnknownDomain])
    } else {
        t.init.push_str("\n(agentat nowhere)");
        (t, &[Status::Malformed])
    }
}

fn arg(name: &str, default: usize) -> usize {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn arg_str(name: &str) -> Option<String> {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1).cloned())
}

fn rss_kib(pid: u32) -> u64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("VmRSS:"))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        })
        .unwrap_or(0)
}

/// p50, p99 and max in microseconds.
fn quantiles(v: &mut [Duration]) -> (f64, f64, f64) {
    if v.is_empty() {
        return (0.0, 0.0, 0.0);
    }
    v.sort();
    let at = |q: f64| v[((v.len() as f64 - 1.0) * q).round() as usize].as_secs_f64() * 1e6;
    (at(0.5), at(0.99), at(1.0))
}

/// `n` requests one after the other, each after `pause`: their overheads.
fn overheads(
    c: &Client,
    n: usize,
    task: &Task,
    expect: Status,
    first: u64,
    pause: Duration,
) -> Vec<Duration> {
    (0..n)
        .map(|i| {
            std::thread::sleep(pause);
            let r = c.plan(first + i as u64, task, TIMEOUT).expect("answer");
            assert_eq!(r.status, expect, "{}", r.text);
            r.round_trip.saturating_sub(r.handled)
        })
        .collect()
}

/// `n` requests to the daemon (each answered `expect`) and `n` to the bare server, in turns
/// of `TURN`, each after `pause`: the daemon's overheads and the bare round trips (less the
/// bare server's own handling: its wait, and zeroing the answer).
fn interleaved(
    daemon: &Client,
    bare: &Client,
    n: usize,
    (task, expect): (&Task, Status),
    first: u64,
    pause: Duration,
) -> (Vec<Duration>, Vec<Duration>) {
    let (mut d, mut b) = (Vec::new(), Vec::new());
    for start in (0..n).step_by(TURN) {
        let (k, id) = (TURN.min(n - start), first + start as u64);
        d.extend(overheads(daemon, k, task, expect, id, pause));
        // The bare server's zeroed answer reads as `Planned`, with no text.
        b.extend(overheads(bare, k, task, Status::Planned, id, pause));
    }
    (d, b)
}

/// A report row: `kind`'s overheads, and for the rows with the control the bare round trips
/// beside them and our share (daemon minus bare) at p50.
fn row(kind: &str, v: &mut [Duration], bare: Option<&mut [Duration]>) -> String {
    let (p50, p99, max) = quantiles(v);
    let control = bare.map_or_else(
        || "– | – | –".to_string(),
        |b| {
            let (b50, b99, _) = quantiles(b);
            format!("{b50:.1} | {b99:.1} | {:.1}", p50 - b50)
        },
    );
    format!(
        "| {} | {kind} | {p50:.1} | {p99:.1} | {max:.1} | {control} |",
        v.len()
    )
}

/// The control server: the daemon's services with its payloads (`Services::create`), its
/// service variant, and its waiting (a `WaitSet` on the `<instance>/daemon` listener, the
/// answer announced on `<instance>/clients`), but no work: every request is answered at
/// once (or after `delay` asleep, or working through `WORK_BYTES` of memory) with a zeroed
/// response, on the thread that woke. Runs until SIGTERM.
fn bare_server(spec: &str) {
    type S = ipc_threadsafe::Service;
    let f: Vec<&str> = spec.split_whitespace().collect();
    let (instance, delay, work) = match f[..] {
        [i, ms, mode @ ("sleep" | "work")] => match ms.parse() {
            Ok(ms) => (i, Duration::from_millis(ms), mode == "work"),
            Err(_) => panic!("{BARE}={spec}: DELAY_MS is not a number"),
        },
        _ => panic!("{BARE}={spec}: expected INSTANCE DELAY_MS sleep|work"),
    };
    let weights = if work {
        vec![1u8; WORK_BYTES]
    } else {
        Vec::new()
    };
    quiet_iceoryx2();
    let node = NodeBuilder::new().create::<S>().expect("node");
    let limits = Limits {
        max_clients: 2,
        requests_per_client: 1,
    };
    let svc = Services::create(&node, instance, limits).expect("services");
    let server = svc
        .plan
        .server_builder()
        .backpressure_strategy(BackpressureStrategy::DiscardData)
        .create()
        .expect("server");
    let listener = svc.daemon.listener_builder().create().expect("listener");
    let notify = svc.clients.notifier_builder().create().expect("notifier");
    let waitset = WaitSetBuilder::new().create::<S>().expect("wait set");
    let _woken = waitset.attach_notification(&listener).expect("attach");
    waitset
        .wait_and_process(|_| {
            listener.try_wait(|_| {}).expect("listener");
            while let Some(active) = server.receive().expect("receive") {
                let received = Instant::now();
                if work {
                    stream_through(&weights, delay);
                } else {
                    std::thread::sleep(delay);
                }
                let mut r = active.loan_uninit().expect("loan");
                let p = zero_in_place(r.payload_mut());
                p.task_id = active.payload().task_id;
                p.handled_ns = received.elapsed().as_nanos() as u64;
                // SAFETY: zero_in_place initialized the payload.
                unsafe { r.assume_init() }.send().expect("send");
                notify
                    .notify_with_custom_event_id(RESPONSE_SENT)
                    .expect("notify");
            }
            CallbackProgression::Continue
        })
        .expect("wait set");
}

/// Reads `buf` a cache line at a time, over and over, for `how_long`.
fn stream_through(buf: &[u8], how_long: Duration) {
    let t = Instant::now();
    let mut sum = 0u64;
    while t.elapsed() < how_long {
        sum += buf.iter().step_by(64).map(|&b| u64::from(b)).sum::<u64>();
    }
    std::hint::black_box(sum);
}

/// One spinner per vCPU at nice 19: no vCPU halts while they run (on this Firecracker guest
/// an idle vCPU halts to the host, and waking it is part of what an idle box measures;
/// bench/results/ipc.md, session 4 run 4), and any other process preempts them.
fn spinners() -> Vec<Child> {
    let n = std::thread::available_parallelism().map_or(1, |n| n.get());
    (0..n)
        .map(|_| {
            Command::new("nice")
                .args(["-n", "19", "sh", "-c", "while :; do :; done"])
                .spawn()
                .expect("spinner")
        })
        .collect()
}

/// A bare server process on `instance` answering after `delay` (`mode`: `sleep` or `work`),
/// and a client of it.
fn start_bare(instance: &str, delay: Duration, mode: &str) -> (Child, Client) {
    let server = Command::new(std::env::current_exe().expect("exe"))
        .env(BARE, format!("{instance} {} {mode}", delay.as_millis()))
        .spawn()
        .expect("bare server");
    let client = Client::connect_wait(instance, TIMEOUT).expect("bare server up");
    (server, client)
}

/// SIGTERM, and the exit status.
fn terminate(mut child: Child) -> std::process::ExitStatus {
    let _ = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status();
    child.wait().expect("wait")
}

/// A soak client process: `count` requests, one line `reply SENT GOT STATUS OVERHEAD_NS
/// KIND` each (`KIND` 0 for planned, 1 for refused), then `done`.
fn soak_client(spec: &str) {
    let f: Vec<&str> = spec.split_whitespace().collect();
    let [instance, first, count, plan_every] = f[..] else {
        panic!("{ROLE}={spec}: expected INSTANCE FIRST COUNT PLAN_EVERY");
    };
    let parse = |s: &str| s.parse::<u64>().expect("number");
    let (first, count, plan_every) = (parse(first), parse(count), parse(plan_every) as usize);
    let c = Client::connect(instance).expect("client");
    let mut out = std::io::stdout().lock();
    for k in 0..count {
        let (task, allowed) = soak_task(k as usize, plan_every);
        let id = first + k;
        let r = c.plan(id, &task, TIMEOUT).expect("answer");
        assert!(
            allowed.contains(&r.status),
            "{id}: {:?} {}",
            r.status,
            r.text
        );
        let kind = u8::from(allowed[0] != Status::Planned);
        writeln!(
            out,
            "reply {id} {} {:?} {} {kind}",
            r.task_id,
            r.status,
            r.round_trip.saturating_sub(r.handled).as_nanos()
        )
        .expect("stdout");
    }
    writeln!(out, "done").expect("stdout");
}

fn commit() -> String {
    let git = |args: &[&str]| {
        Command::new("git")
            .args(args)
            .output()
            .ok()
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
            .unwrap_or_default()
    };
    let head = git(&["rev-parse", "--short", "HEAD"]);
    let dirty = !git(&["status", "--porcelain", "--untracked-files=no"]).is_empty();
    format!(
        "{head}{}",
        if dirty {
            " (with uncommitted changes)"
        } else {
            ""
        }
    )
}

fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("model name"))
                .map(|v| v.trim_start_matches([' ', '\t', ':']).to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into())
}

fn load() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_default()
}

fn main() {
    if let Ok(spec) = std::env::var(ROLE) {
        soak_client(&spec);
        return;
    }
    if let Ok(spec) = std::env::var(BARE) {
        bare_server(&spec);
        return;
    }
    let refused = arg("--refused", 2000);
    let idle = arg("--idle", 50);
    let planned = arg("--planned", 20);
    let soak = arg("--soak", 10_000);
    let clients = arg("--clients", 4).max(1);
    let plan_every = arg("--plan-every", 100).max(1);
    let threads = arg("--threads", 2).max(1);
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let dir = tempfile::tempdir().expect("tempdir");
    let instance = format!("bench{}", std::process::id());
    let cfg = dir.path().join("serve.toml");
    std::fs::write(
        &cfg,
        format!(
            "instance = \"{instance}\"\nbundles = [\"{}\"]\nbanks_dir = \"banks\"\nthreads = {threads}\nmax_plan_tokens = 1\nqueue = 2\nrequests_per_client = 1\nmax_clients = {}\n",
            root.join("models/minecraft").display(),
            clients + 2
        ),
    )
    .expect("config");
    let load_before = load();
    let t_start = utc_now();
    let daemon: Child = Command::new(env!("CARGO_BIN_EXE_nesypr"))
        .args(["serve", "--config"])
        .arg(&cfg)
        .stderr(std::fs::File::create(dir.path().join("serve.log")).expect("log"))
        .spawn()
        .expect("nesypr serve");
    let c = Client::connect_wait(&instance, TIMEOUT).expect("daemon up");
    let (bare_server, bare) = start_bare(&format!("{instance}-bare"), Duration::ZERO, "sleep");
    let (slow_server, slow) = start_bare(&format!("{instance}-slow"), PLAN_LIKE, "sleep");
    let (work_server, working) = start_bare(&format!("{instance}-work"), PLAN_LIKE, "work");
    let mut unknown = tiny();
    unknown.domain = "sokoban".into();

    let mut report = String::new();
    let mut line = |s: String| {
        println!("{s}");
        report.push_str(&s);
        report.push('\n');
    };
    line("| requests | kind | overhead p50 µs | p99 µs | max µs | bare iceoryx2 p50 µs | bare p99 µs | our share p50 µs |".into());
    line("| --- | --- | --- | --- | --- | --- | --- | --- |".into());
    let busy_too = std::env::args().any(|a| a == "--conditions");
    for busy in [false, true].into_iter().take(1 + usize::from(busy_too)) {
        let spinning = if busy { spinners() } else { Vec::new() };
        let under = if busy { ", both vCPUs busy" } else { "" };
        let refusal = (&unknown, Status::UnknownDomain);
        let (mut d, mut b) = interleaved(&c, &bare, refused, refusal, 1, Duration::ZERO);
        line(row(
            &format!("refused by the IPC thread (unknown domain), back to back{under}"),
            &mut d,
            Some(&mut b),
        ));
        for (k, pause) in IDLE.into_iter().enumerate() {
            let first = 500_000 + 10_000 * k as u64;
            let (mut d, mut b) = interleaved(&c, &bare, idle, refusal, first, pause);
            line(row(
                &format!(
                    "refused by the IPC thread, each after {} ms idle{under}",
                    pause.as_millis()
                ),
                &mut d,
                Some(&mut b),
            ));
        }
        for mut spinner in spinning {
            let _ = spinner.kill();
            let _ = spinner.wait();
        }
    }
    let task = tiny();
    for (first, control, how) in [
        (1_000_000, &slow, "asleep"),
        (2_000_000, &working, "streaming through 96 MiB"),
    ] {
        let t0 = Instant::now();
        let (mut v, mut b) = interleaved(
            &c,
            control,
            planned,
            (&task, Status::Planned),
            first,
            Duration::ZERO,
        );
        let per_plan = t0.elapsed().as_secs_f64() / planned.max(1) as f64 - PLAN_LIKE.as_secs_f64();
        line(row(
            &format!(
                "planned (1 plan token, {:.0} ms a plan; bare: answered after {} ms {how})",
                per_plan * 1e3,
                PLAN_LIKE.as_millis()
            ),
            &mut v,
            Some(&mut b),
        ));
    }

    // The soak.
    let pid = daemon.id();
    let rss0 = rss_kib(pid);
    let stop = Arc::new(AtomicBool::new(false));
    let peak = Arc::new(AtomicU64::new(rss0));
    let sampler = {
        let (stop, peak) = (stop.clone(), peak.clone());
        std::thread::spawn(move || {
            while !stop.load(Ordering::Relaxed) {
                peak.fetch_max(rss_kib(pid), Ordering::Relaxed);
                std::thread::sleep(Duration::from_millis(100));
            }
        })
    };
    let each = soak / clients;
    let t0 = Instant::now();
    let kids: Vec<(u64, Child)> = (0..clients)
        .map(|k| {
            let first = 10_000_000 * (k as u64 + 1);
            let child = Command::new(std::env::current_exe().expect("exe"))
                .env(ROLE, format!("{instance} {first} {each} {plan_every}"))
                .stdout(Stdio::piped())
                .spawn()
                .expect("soak client");
            (first, child)
        })
        .collect();
    let readers: Vec<_> = kids
        .into_iter()
        .map(|(first, mut child)| {
            let out = BufReader::new(child.stdout.take().expect("stdout"));
            std::thread::spawn(move || {
                let lines: Vec<String> = out.lines().map_while(Result::ok).collect();
                let status = child.wait().expect("soak client");
                (first, lines, status)
            })
        })
        .collect();
    let mut answered = 0usize;
    let mut statuses = std::collections::BTreeMap::<String, usize>::new();
    let (mut over_refused, mut over_planned) = (Vec::new(), Vec::new());
    for r in readers {
        let (first, lines, status) = r.join().expect("reader");
        assert!(status.success(), "a soak client failed: {status}");
        assert_eq!(lines.last().map(String::as_str), Some("done"));
        let mut seen = vec![0u32; each];
        for l in lines.iter().filter_map(|l| l.strip_prefix("reply ")) {
            let f: Vec<&str> = l.split_whitespace().collect();
            let [sent, got, st, ns, kind] = f[..] else {
                panic!("bad line {l}");
            };
            assert_eq!(sent, got, "the answer is to the request sent");
            let sent: u64 = sent.parse().expect("id");
            seen[(sent - first) as usize] += 1;
            *statuses.entry(st.to_string()).or_default() += 1;
            let d = Duration::from_nanos(ns.parse().expect("ns"));
            if kind == "0" {
                over_planned.push(d);
            } else {
                over_refused.push(d);
            }
            answered += 1;
        }
        assert!(
            seen.iter().all(|&n| n == 1),
            "every request of client {first} answered exactly once"
        );
    }
    let wall = t0.elapsed();
    stop.store(true, Ordering::Relaxed);
    sampler.join().expect("sampler");
    let rss1 = rss_kib(pid);
    let peak = peak.load(Ordering::Relaxed).max(rss1);
    let sent = each * clients;
    line(row(
        &format!("soak, {clients} client processes: refused (unknown domain, malformed)"),
        &mut over_refused,
        None,
    ));
    line(row(
        &format!("soak, {clients} client processes: planned or busy"),
        &mut over_planned,
        None,
    ));
    line(String::new());
    let growth = |to: u64| (to as f64 / rss0.max(1) as f64 - 1.0) * 100.0;
    line(format!(
        "Soak: {sent} requests sent, {answered} answered, each exactly once, to itself ({}); {:.1} s. Daemon resident memory {rss0} kB before, {rss1} kB after ({:+.2} %), peak {peak} kB ({:+.2} %).",
        statuses
            .iter()
            .map(|(s, n)| format!("{s} {n}"))
            .collect::<Vec<_>>()
            .join(", "),
        wall.as_secs_f64(),
        growth(rss1),
        growth(peak)
    ));
    assert_eq!(answered, sent, "every request answered");

    line(format!(
        "Daemon exit after SIGTERM: {}; bare servers: {}, {}, {}.",
        terminate(daemon),
        terminate(bare_server),
        terminate(slow_server),
        terminate(work_server)
    ));
    line(String::new());
    line(format!(
        "Machine: {}, {} cores; load average {load_before} before, {} after. Commit {}, started {t_start}.",
        cpu_model(),
        std::thread::available_parallelism().map_or(0, |n| n.get()),
        load(),
        commit()
    ));
    if let Some(out) = arg_str("--out") {
        std::fs::write(&out, &report).unwrap_or_else(|e| panic!("{out}: {e}"));
    }
}

/// The current UTC time as `YYYY-MM-DD HH:MM UTC` (from `date`, to need no date crate).
fn utc_now() -> String {
    Command::new("date")
        .args(["-u", "+%Y-%m-%d %H:%M UTC"])
        .output()
        .ok()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_default()
}
