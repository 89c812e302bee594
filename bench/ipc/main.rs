//! The daemon's IPC cost per request: a real `nesypr serve` on models/minecraft, clients
//! waiting on events (never polling); for every answer, the client's round trip minus the
//! daemon's own handling time (`PlanResponse::handled_ns`, receipt to answer). Then a soak:
//! concurrent clients, exactly one answer per request, and the daemon's resident memory
//! before and after.
//!
//! `cargo bench --bench ipc -- [--refused N] [--planned N] [--soak N] [--clients N]`
//! (defaults 2000, 100, 400, 4). Refused requests (unknown domain) are answered by the
//! IPC thread; planned ones go through the planner thread and the runtime (the smallest real
//! task, one plan token), so their overhead includes the hand-over between the threads and
//! the wake-up of a client that slept through the plan. Results: bench/results/ipc.md.

use std::path::PathBuf;
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use nesypr::ipc::{Client, Status, Task};

const TIMEOUT: Duration = Duration::from_secs(300);

fn tiny() -> Task {
    Task {
        domain: "minecraft".into(),
        objects: "agent - agent\nloc-0-0 - static\nloc-0-1 - static".into(),
        init: "(agentat loc-0-0)\n(handsfree agent)\n(move loc-0-0)\n(move loc-0-1)".into(),
        goal: "(agentat loc-0-1)".into(),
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

/// p50, p99 and max of `v` in microseconds.
fn summary(v: &mut [Duration]) -> (f64, f64, f64) {
    v.sort();
    let at = |q: f64| v[((v.len() as f64 - 1.0) * q).round() as usize].as_secs_f64() * 1e6;
    (at(0.5), at(0.99), at(1.0))
}

fn overheads(c: &Client, n: usize, task: &Task, expect: Status, first: u64) -> Vec<Duration> {
    (0..n)
        .map(|i| {
            let r = c.plan(first + i as u64, task, TIMEOUT).expect("answer");
            assert_eq!(r.status, expect, "{}", r.text);
            r.round_trip.saturating_sub(r.handled)
        })
        .collect()
}

fn main() {
    let refused = arg("--refused", 2000);
    let planned = arg("--planned", 100);
    let soak = arg("--soak", 400);
    let clients = arg("--clients", 4).max(1);
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let dir = tempfile::tempdir().expect("tempdir");
    let instance = format!("bench{}", std::process::id());
    let cfg = dir.path().join("serve.toml");
    std::fs::write(
        &cfg,
        format!(
            "instance = \"{instance}\"\nbundles = [\"{}\"]\nbanks_dir = \"banks\"\nthreads = 2\nmax_plan_tokens = 1\nqueue = {clients}\nrequests_per_client = 1\nmax_clients = {}\n",
            root.join("models/minecraft").display(),
            clients + 2
        ),
    )
    .expect("config");
    let mut daemon: Child = Command::new(env!("CARGO_BIN_EXE_nesypr"))
        .args(["serve", "--config"])
        .arg(&cfg)
        .stderr(std::fs::File::create(dir.path().join("serve.log")).expect("log"))
        .spawn()
        .expect("nesypr serve");
    let c = Client::connect_wait(&instance, TIMEOUT).expect("daemon up");
    let mut unknown = tiny();
    unknown.domain = "none".into();

    println!("| requests | kind | overhead p50 µs | p99 µs | max µs |");
    println!("| --- | --- | --- | --- | --- |");
    let mut v = overheads(&c, refused, &unknown, Status::UnknownDomain, 1);
    let (p50, p99, max) = summary(&mut v);
    println!("| {refused} | refused by the IPC thread | {p50:.1} | {p99:.1} | {max:.1} |");
    let t0 = Instant::now();
    let mut v = overheads(&c, planned, &tiny(), Status::Planned, 1_000_000);
    let per_plan = t0.elapsed().as_secs_f64() / planned.max(1) as f64;
    let (p50, p99, max) = summary(&mut v);
    println!(
        "| {planned} | planned (1 token, {:.0} ms per plan) | {p50:.1} | {p99:.1} | {max:.1} |",
        per_plan * 1e3
    );

    // Soak: `clients` threads, each its own client (node), `soak` planned requests in all.
    let rss0 = rss_kib(daemon.id());
    let t0 = Instant::now();
    let each = soak / clients;
    let threads: Vec<_> = (0..clients)
        .map(|k| {
            let instance = instance.clone();
            std::thread::spawn(move || {
                let c = Client::connect(&instance).expect("client");
                let first = 2_000_000 + (k * each) as u64;
                let mut ids = Vec::with_capacity(each);
                let mut over = Vec::with_capacity(each);
                for i in 0..each {
                    let id = first + i as u64;
                    let r = c.plan(id, &tiny(), TIMEOUT).expect("answer");
                    assert_eq!(r.status, Status::Planned, "{}", r.text);
                    ids.push(r.task_id);
                    over.push(r.round_trip.saturating_sub(r.handled));
                }
                (ids, over)
            })
        })
        .collect();
    let mut ids = Vec::new();
    let mut over = Vec::new();
    for t in threads {
        let (i, o) = t.join().expect("client thread");
        ids.extend(i);
        over.extend(o);
    }
    let wall = t0.elapsed();
    let rss1 = rss_kib(daemon.id());
    let sent = each * clients;
    let mut unique = ids.clone();
    unique.sort();
    unique.dedup();
    let (p50, p99, max) = summary(&mut over);
    println!("| {sent} | soak, {clients} concurrent clients | {p50:.1} | {p99:.1} | {max:.1} |");
    println!();
    println!(
        "soak: {sent} sent, {} answers, {} distinct, {:.0} s; daemon RSS {rss0} kB → {rss1} kB ({:+.2} %)",
        ids.len(),
        unique.len(),
        wall.as_secs_f64(),
        (rss1 as f64 / rss0.max(1) as f64 - 1.0) * 100.0
    );
    assert_eq!(unique.len(), sent, "every request answered exactly once");
    let _ = Command::new("kill")
        .args(["-TERM", &daemon.id().to_string()])
        .status();
    let status = daemon.wait().expect("daemon");
    println!("daemon exit after SIGTERM: {status}");
}
