//! The iceoryx2 0.10 behaviours the daemon's design relies on or works around (issue 8 §5,
//! docs/ipc.md), each measured here with real processes where a process boundary matters:
//! this test binary re-runs itself with NESYPR_ICE_ROLE set to play the other process.

use std::io::{BufRead, BufReader, Write};
use std::os::unix::fs::PermissionsExt;
use std::os::unix::process::ExitStatusExt;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::PortFactory;
use nesypr::ipc::client::{Look, look};

const ROLE: &str = "NESYPR_ICE_ROLE";
const SERVICE: &str = "NESYPR_ICE_SERVICE";
/// The iceoryx2 prefix of a test that must not see other processes' nodes.
const PREFIX: &str = "NESYPR_ICE_PREFIX";

/// A service name no other test (or run) uses.
fn unique(tag: &str) -> String {
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    format!("nesypr-test/{tag}/{}-{t}", std::process::id())
}

fn node() -> Node<ipc::Service> {
    set_log_level(LogLevel::Fatal);
    match std::env::var(PREFIX) {
        Ok(p) => isolated_node(&p),
        Err(_) => NodeBuilder::new().create::<ipc::Service>().expect("node"),
    }
}

/// A node in a namespace of its own (`prefix`) that never removes dead nodes by itself.
/// iceoryx2's defaults remove every dead node of the machine whenever any process creates or
/// drops a node or opens a service, which would hide what a blocked publisher does.
fn isolated_node(prefix: &str) -> Node<ipc::Service> {
    let mut c = Config::default();
    c.global.prefix = FileName::new(prefix.as_bytes()).expect("prefix");
    c.global.node.cleanup_dead_nodes_on_creation = false;
    c.global.node.cleanup_dead_nodes_on_destruction = false;
    c.global.service.cleanup_dead_nodes_on_open = false;
    NodeBuilder::new()
        .config(&c)
        .create::<ipc::Service>()
        .expect("node")
}

/// Opens the no-overflow topic of these tests: a subscriber buffer of 2 samples.
fn topic(
    node: &Node<ipc::Service>,
    name: &str,
) -> iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, u64, ()> {
    node.service_builder(&ServiceName::new(name).expect("name"))
        .publish_subscribe::<u64>()
        .enable_safe_overflow(false)
        .subscriber_max_buffer_size(2)
        .history_size(0)
        .open_or_create()
        .expect("service")
}

/// Starts this binary as `role` on `service` and waits for its first line (`ready`).
#[expect(
    clippy::zombie_processes,
    reason = "the child is handed to the caller, who waits for it"
)]
fn spawn(
    role: &str,
    service: &str,
    prefix: Option<&str>,
) -> (Child, BufReader<std::process::ChildStdout>) {
    let mut cmd = Command::new(std::env::current_exe().expect("exe"));
    cmd.args(["child_role", "--exact", "--nocapture", "--test-threads=1"])
        .env(ROLE, role)
        .env(SERVICE, service)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped());
    if let Some(p) = prefix {
        cmd.env(PREFIX, p);
    }
    let mut child = cmd.spawn().expect("spawn");
    let mut out = BufReader::new(child.stdout.take().expect("stdout"));
    let mut line = String::new();
    loop {
        line.clear();
        if out.read_line(&mut line).expect("read") == 0 {
            let status = child.wait();
            panic!("{role} died before ready: {status:?}");
        }
        if line.trim_end().ends_with("ready") {
            return (child, out);
        }
    }
}

/// The other process of these tests: does nothing unless re-run with NESYPR_ICE_ROLE.
#[test]
fn child_role() {
    let (Ok(role), Ok(service)) = (std::env::var(ROLE), std::env::var(SERVICE)) else {
        return;
    };
    let node = node();
    match role.as_str() {
        "attached-subscriber" => {
            let t = topic(&node, &service);
            let sub = t.subscriber_builder().create().expect("subscriber");
            while t.dynamic_config().number_of_publishers() == 0 {
                std::thread::sleep(Duration::from_millis(1));
            }
            sub.update_connections().expect("attach");
            println!("ready");
            std::thread::sleep(Duration::from_secs(60));
        }
        "sleep-then-wait" | "wait-sleep-wait" => {
            if role == "wait-sleep-wait" {
                // The first wait installs iceoryx2's SIGTERM / SIGINT handlers.
                let _ = node.wait(Duration::ZERO);
            }
            println!("ready");
            std::thread::sleep(Duration::from_millis(600));
            println!("slept");
            println!("wait: {:?}", node.wait(Duration::from_millis(1)));
        }
        // A server that answers its first request on cue (a line on stdin) and drops the
        // request at once, as the daemon does; it lives on until stdin closes.
        "answer-on-cue" => {
            let server = request_response(&node, &service)
                .server_builder()
                .create()
                .expect("server");
            println!("ready");
            let t0 = Instant::now();
            let active = loop {
                if let Some(a) = server.receive().expect("receive") {
                    break a;
                }
                assert!(t0.elapsed() < Duration::from_secs(60), "no request came");
                std::thread::sleep(Duration::from_millis(1));
            };
            println!("received");
            let mut stdin = std::io::stdin().lines();
            stdin.next();
            active.send_copy(*active.payload() + 1).expect("answer");
            drop(active);
            println!("answered");
            stdin.for_each(drop);
        }
        r => panic!("unknown role {r}"),
    }
}

/// The plain request-response service of these tests, `u64` → `u64`.
fn request_response(
    node: &Node<ipc::Service>,
    name: &str,
) -> iceoryx2::service::port_factory::request_response::PortFactory<ipc::Service, u64, (), u64, ()>
{
    node.service_builder(&ServiceName::new(name).expect("name"))
        .request_response::<u64, u64>()
        .open_or_create()
        .expect("service")
}

/// Found in session 3: a `PendingResponse` reads `is_connected() == false` as soon as the
/// server drops the `ActiveRequest`, which the daemon does right after sending the answer, so
/// the answer may be waiting in a request that already reads disconnected. A client that
/// looked at `receive()` (empty) and *then* at `is_connected()` (false) took an answer that
/// landed between the two for a vanished daemon (once in 200,000 requests of bench/ipc).
/// `nesypr::ipc::client::look`, the clients' one look at a request in flight, reads
/// `is_connected` first; this test makes a server process answer and drop exactly between
/// the two reads, and fails if `look` reads them the other way round.
#[test]
fn an_answer_between_the_two_reads_is_not_taken_for_a_vanished_server() {
    let name = unique("answer-drop");
    let (mut server, mut out) = spawn("answer-on-cue", &name, None);
    let mut cue = server.stdin.take().expect("stdin");
    let node = node();
    let client = request_response(&node, &name)
        .client_builder()
        .create()
        .expect("client");
    let pending = client.send_copy(41).expect("send");
    let mut line = String::new();
    let mut next_line = |out: &mut BufReader<_>| {
        line.clear();
        out.read_line(&mut line).expect("read");
        line.trim().to_string()
    };
    assert_eq!(next_line(&mut out), "received");

    let mut first_receive = None;
    let looked = look(
        || pending.is_connected(),
        || {
            let r = pending.receive().map(|r| r.map(|a| *a));
            first_receive = Some(r);
            // The server answers and lets go of the request between the two reads.
            writeln!(cue, "answer").expect("cue");
            assert_eq!(next_line(&mut out), "answered");
            r
        },
    )
    .expect("look");
    assert_eq!(
        first_receive,
        Some(Ok(None)),
        "no answer yet at the first receive"
    );
    assert!(
        !pending.is_connected(),
        "iceoryx2: the request reads disconnected once the server dropped it"
    );
    assert_eq!(
        looked,
        Look::Waiting,
        "an answer landing after an empty receive is not a vanished server"
    );
    let again = look(
        || pending.is_connected(),
        || pending.receive().map(|r| r.map(|a| *a)),
    )
    .expect("look");
    assert_eq!(
        again,
        Look::Answered(42),
        "the answer waits in the disconnected request"
    );
    assert_eq!(
        look(
            || pending.is_connected(),
            || pending.receive().map(|r| r.map(|a| *a))
        )
        .expect("look"),
        Look::Gone,
        "answered and let go: nothing more will come"
    );
    drop(cue);
    assert!(server.wait().expect("server").success());
}

/// A subscriber that has not called `receive()` or `update_connections()` is not attached:
/// a publisher's samples only fill its buffer, and once that is full they are dropped
/// (delivered to 0), even with no-overflow and retry-until-delivered. An attached subscriber
/// gets them. The daemon's clients therefore call `update_connections()` on their
/// acknowledgement subscriber before they send feedback.
#[test]
fn an_unattached_subscriber_drops_early_samples() {
    let node = node();
    let name = unique("attach");
    let t = topic(&node, &name);
    let late = t.subscriber_builder().create().expect("subscriber");
    let publisher = t
        .publisher_builder()
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .create()
        .expect("publisher");
    let t0 = Instant::now();
    let delivered: Vec<usize> = (0..4)
        .map(|i| publisher.send_copy(i).expect("send"))
        .collect();
    assert_eq!(
        delivered,
        [1, 1, 0, 0],
        "samples past the unattached buffer are dropped"
    );
    assert!(
        t0.elapsed() < Duration::from_secs(1),
        "and the publisher did not wait"
    );
    let mut got = Vec::new();
    while let Some(s) = late.receive().expect("receive") {
        got.push(*s);
    }
    assert_eq!(got, [0, 1], "samples 2 and 3 are lost");

    let attached = t.subscriber_builder().create().expect("subscriber");
    attached.update_connections().expect("attach");
    late.update_connections().expect("attach");
    for i in 10..12 {
        assert_eq!(publisher.send_copy(i).expect("send"), 2);
    }
    for s in [&late, &attached] {
        let got: Vec<u64> =
            std::iter::from_fn(|| s.receive().expect("receive").map(|x| *x)).collect();
        assert_eq!(got, [10, 11]);
    }
}

/// A subscriber process that attached and was then SIGKILLed leaves a connection whose
/// buffer nobody drains: a no-overflow, retry-until-delivered publisher blocks on it until
/// someone removes the dead node's resources (`Node::try_cleanup_dead_nodes`, which is
/// `Node::list` + `remove_stale_resources`; with iceoryx2's defaults any process that
/// creates or drops a node or opens a service does it too). A discard-data publisher does
/// not wait. The daemon therefore sends with DiscardData and sweeps dead nodes at start and
/// periodically, so that it never depends on another process starting.
#[test]
fn a_dead_subscriber_blocks_a_retrying_publisher_until_cleanup() {
    let prefix = format!("nsyt{}_", std::process::id());
    let this = isolated_node(&prefix);
    let name = unique("dead");
    let t = topic(&this, &name);
    let retrying = t
        .publisher_builder()
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .create()
        .expect("publisher");
    let (mut child, _out) = spawn("attached-subscriber", &name, Some(&prefix));
    retrying.update_connections().expect("connect");
    child.kill().expect("kill");
    child.wait().expect("reap");
    // Fill the dead subscriber's buffer.
    assert_eq!(retrying.send_copy(0).expect("send"), 1);
    assert_eq!(retrying.send_copy(1).expect("send"), 1);

    let discarding = t
        .publisher_builder()
        .backpressure_strategy(BackpressureStrategy::DiscardData)
        .create()
        .expect("publisher");
    let t0 = Instant::now();
    for i in 0..3 {
        discarding.send_copy(i).expect("send");
    }
    assert!(
        t0.elapsed() < Duration::from_millis(100),
        "DiscardData never waits"
    );

    const CLEANUP_AFTER: Duration = Duration::from_millis(400);
    let cleaner = std::thread::spawn(move || {
        std::thread::sleep(CLEANUP_AFTER);
        isolated_node(&prefix).try_cleanup_dead_nodes()
    });
    let t0 = Instant::now();
    let delivered = retrying.send_copy(2).expect("send");
    let waited = t0.elapsed();
    let cleaned = cleaner.join().expect("cleaner");
    assert_eq!(
        cleaned.cleanups, 1,
        "the sweep removed the dead subscriber's node"
    );
    assert!(
        waited >= CLEANUP_AFTER - Duration::from_millis(50),
        "the retrying publisher waited {waited:?}, expected it blocked until the cleanup"
    );
    assert_eq!(
        delivered, 0,
        "after the cleanup the dead subscriber is gone"
    );
    assert_eq!(t.dynamic_config().number_of_subscribers(), 0);
}

/// iceoryx2 installs its SIGTERM / SIGINT handlers at a node's first `wait()`. Before that a
/// SIGTERM kills the process; after it the signal is only recorded, and the process learns of
/// it from the next `node.wait()` (or `WaitSet` run), which returns `TerminationRequest` for
/// either signal (`Interrupt` only when the signal cuts short that wait's own sleep).
/// (The daemon's `WaitSet` reports either signal as `Interrupt`: it is cut short by it.)
/// The daemon waits only in a `WaitSet`, right after start-up, so that SIGTERM lets it flush.
#[test]
fn termination_signals_are_only_seen_through_node_wait() {
    let name = unique("signals");

    let (mut child, _out) = spawn("sleep-then-wait", &name, None);
    signal(&child, "TERM");
    let status = child.wait().expect("wait");
    assert_eq!(
        status.signal(),
        Some(15),
        "no wait() yet: SIGTERM kills ({status:?})"
    );

    for (sig, seen) in [
        ("TERM", "TerminationRequest"),
        ("INT", "TerminationRequest"),
    ] {
        let (mut child, mut out) = spawn("wait-sleep-wait", &name, None);
        signal(&child, sig);
        let rest: Vec<String> = (&mut out).lines().map_while(Result::ok).collect();
        let status = child.wait().expect("wait");
        assert!(
            status.success(),
            "SIG{sig} after wait(): the process lives on ({status:?})"
        );
        assert!(
            rest.iter().any(|l| l == "slept"),
            "it slept through SIG{sig}: {rest:?}"
        );
        assert!(
            rest.iter()
                .any(|l| l.starts_with("wait: Err(") && l.contains(seen)),
            "the next wait() reports {seen}: {rest:?}"
        );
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

/// The shared-memory files of a service are created 0600: only processes of the same user
/// can open the daemon's services (the systemd unit runs clients and daemon as one user).
/// The one exception is iceoryx2's 16-byte global management segment (0666), which holds no
/// payload.
#[test]
fn shared_memory_files_are_private_to_the_user() {
    let shm = std::path::Path::new("/dev/shm");
    let list = || -> std::collections::BTreeSet<std::path::PathBuf> {
        std::fs::read_dir(shm)
            .expect("/dev/shm")
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with("iox2_") && !n.ends_with(".global_mgmt"))
            })
            .collect()
    };
    let before = list();
    let node = node();
    let t = topic(&node, &unique("perm"));
    let _p = t.publisher_builder().create().expect("publisher");
    let _s = t.subscriber_builder().create().expect("subscriber");
    let new: Vec<_> = list().difference(&before).cloned().collect();
    assert!(
        new.len() >= 2,
        "a service with ports has shared memory: {new:?}"
    );
    for f in new {
        let Ok(meta) = std::fs::metadata(&f) else {
            continue; // another test's file, removed meanwhile
        };
        let mode = meta.permissions().mode() & 0o777;
        assert_eq!(mode, 0o600, "{} is {mode:o}", f.display());
    }
}

/// A service opened with iceoryx2's defaults admits 2 publishers, 8 subscribers and 20
/// nodes; the daemon creates its services with limits from its config instead
/// (`max_clients`), and clients only open them.
#[test]
fn per_service_defaults_are_2_publishers_8_subscribers_20_nodes() {
    let name = unique("defaults");
    let sn = ServiceName::new(&name).expect("name");
    let node = node();
    let svc = node
        .service_builder(&sn)
        .publish_subscribe::<u64>()
        .open_or_create()
        .expect("service");
    let p: Vec<_> = (0..2)
        .map(|_| svc.publisher_builder().create().expect("publisher"))
        .collect();
    let third = svc.publisher_builder().create();
    assert!(
        matches!(third, Err(e) if format!("{e:?}").contains("ExceedsMaxSupportedPublishers")),
        "a third publisher is refused"
    );
    let s: Vec<_> = (0..8)
        .map(|_| svc.subscriber_builder().create().expect("subscriber"))
        .collect();
    let ninth = svc.subscriber_builder().create();
    assert!(
        matches!(ninth, Err(e) if format!("{e:?}").contains("ExceedsMaxSupportedSubscribers")),
        "a ninth subscriber is refused"
    );
    // This node is one; 19 more may open the service, the 21st node may not.
    let mut nodes = Vec::new();
    let mut opened = 1;
    loop {
        let n = NodeBuilder::new().create::<ipc::Service>().expect("node");
        match n.service_builder(&sn).publish_subscribe::<u64>().open() {
            Ok(s) => {
                opened += 1;
                nodes.push((n, s));
            }
            Err(e) => {
                assert!(
                    format!("{e:?}").contains("ExceedsMaxNumberOfNodes"),
                    "{e:?}"
                );
                break;
            }
        }
        assert!(opened <= 20, "more than 20 nodes opened the service");
    }
    assert_eq!(opened, 20);
    drop((p, s));
}
