//! The daemon: two threads around a bounded queue.
//!
//! - The **IPC thread** owns the server and subscriber ports. It sleeps in an iceoryx2
//!   `WaitSet` (woken by the `<instance>/daemon` event, by the dead-node sweep interval, and
//!   by SIGTERM / SIGINT, which iceoryx2 reports only through its waits), checks each request
//!   (lengths, UTF-8, domain, PDDL) and answers a refusal at once, queues the rest, and
//!   answers `Busy` when the queue is full. It never plans, so a busy daemon still answers in
//!   microseconds.
//! - The **planner thread** owns the planner (the bundles' runtimes: loaded once, warmed up
//!   before the first request is taken). It applies feedback first, then plans, and answers
//!   through the request it was handed (iceoryx2's thread-safe service variant lets the
//!   request cross threads).
//!
//! On SIGTERM / SIGINT the queue is closed: queued feedback is still applied (each one is
//! committed to its bank file before it is acknowledged), queued requests are answered
//! `ShuttingDown`, the planner is dropped, and `serve` returns.

use std::sync::Arc;
use std::sync::mpsc;
use std::time::{Duration, Instant};

use iceoryx2::active_request::ActiveRequest;
use iceoryx2::node::{Node, NodeBuilder, NodeState, NodeView};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::server::Server;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::{CallbackProgression, NodeName, WaitSetBuilder, ipc_threadsafe};
use iceoryx2::service::port_factory::PortFactory;
use iceoryx2::waitset::WaitSetRunResult;
use tracing::{debug, info, warn};

use crate::pddl::{Domain, Problem};

use super::IpcError;
use super::config::DaemonConfig;
use super::payload::{
    AckStatus, Feedback, FeedbackAck, PlanRequest, PlanResponse, Status, put, put_truncated,
    zero_in_place,
};
use super::queue::{Job, Queue};
use super::request::Sections;
use super::services::{self, ACK_SENT, Limits, REQUEST_SENT, RESPONSE_SENT, Services, ice};

type S = ipc_threadsafe::Service;
type Active = ActiveRequest<S, PlanRequest, (), PlanResponse, ()>;

/// What the planner made of one task.
#[derive(Debug, Clone, Default)]
pub struct Planned {
    pub actions: Vec<String>,
    pub tokens_in: usize,
    pub tokens_out: usize,
    /// The plan simulated on the request's problem (`pddl::Validation`).
    pub steps_applicable: usize,
    pub goals_met: usize,
    pub goals_total: usize,
    pub goal_reached: bool,
    pub prefill: Duration,
    pub reconstruct: Duration,
    pub decode: Duration,
}

/// What the daemon plans with: it owns the bundles' runtimes and their banks.
pub trait Planner {
    /// The domains served, in a fixed order; requests name one by its PDDL name.
    fn domains(&self) -> &[Domain];
    /// Plans task `task_id` of `domains()[domain]`; the error text goes to the client.
    fn plan(&mut self, task_id: u64, domain: usize, problem: &Problem) -> Result<Planned, String>;
    /// Applies an executor's verdict to the banks, committed before it returns: the bank
    /// event number that holds it, or `Ok(None)` when no planned task awaits feedback under
    /// that id.
    fn feedback(&mut self, task_id: u64, success: bool) -> Result<Option<u64>, String>;
}

/// What a daemon did, returned when it stops.
#[derive(Debug, Clone, Default)]
pub struct Summary {
    pub planned: u64,
    pub refused: u64,
    pub busy: u64,
    pub feedback_applied: u64,
}

struct PlanJob {
    active: Active,
    task_id: u64,
    domain: usize,
    problem: Problem,
    received: Instant,
}

/// The ports a thread answers through.
struct Answer {
    ack: Publisher<S, FeedbackAck, ()>,
    notify: Notifier<S>,
    /// Wakes the IPC thread: iceoryx2 lets the server hold only `requests_per_client`
    /// requests of one client, so a client's next request may be waiting until the planner
    /// thread has released the one it answered.
    released: Notifier<S>,
}

impl Answer {
    fn new(s: &Services<S>) -> Result<Self, IpcError> {
        Ok(Answer {
            ack: s
                .ack
                .publisher_builder()
                .backpressure_strategy(iceoryx2::prelude::BackpressureStrategy::DiscardData)
                .create()
                .map_err(ice("creating the acknowledgement publisher"))?,
            notify: s
                .clients
                .notifier_builder()
                .create()
                .map_err(ice("creating the client notifier"))?,
            released: s
                .daemon
                .notifier_builder()
                .create()
                .map_err(ice("creating the release notifier"))?,
        })
    }

    /// Sends the one response to `active`; a client that died meanwhile is not an error.
    fn respond(
        &self,
        active: &Active,
        received: Instant,
        fill: impl FnOnce(&mut PlanResponse),
    ) -> Result<(), IpcError> {
        let mut r = active.loan_uninit().map_err(ice("loaning a response"))?;
        let p = zero_in_place(r.payload_mut());
        p.task_id = active.payload().task_id;
        fill(p);
        p.handled_ns = received.elapsed().as_nanos() as u64;
        // SAFETY: zero_in_place initialized the payload.
        let r = unsafe { r.assume_init() };
        r.send().map_err(ice("sending a response"))?;
        self.notify
            .notify_with_custom_event_id(RESPONSE_SENT)
            .map_err(ice("notifying the clients"))?;
        Ok(())
    }

    fn refuse(
        &self,
        active: &Active,
        received: Instant,
        status: Status,
        why: &str,
    ) -> Result<(), IpcError> {
        self.respond(active, received, |p| {
            p.status = status as u32;
            p.text_len = put_truncated(&mut p.text, why);
        })
    }

    fn ack(&self, task_id: u64, status: AckStatus, seq: u64) -> Result<(), IpcError> {
        self.ack
            .send_copy(FeedbackAck {
                task_id,
                status: status as u32,
                _reserved: 0,
                seq,
            })
            .map_err(ice("publishing an acknowledgement"))?;
        self.notify
            .notify_with_custom_event_id(ACK_SENT)
            .map_err(ice("notifying the clients"))?;
        Ok(())
    }
}

/// Runs the daemon until SIGTERM or SIGINT. `open` builds the planner on the planner thread
/// (the runtimes stay on the thread that uses them).
pub fn serve<P, F>(cfg: &DaemonConfig, open: F) -> Result<Summary, IpcError>
where
    P: Planner,
    F: FnOnce() -> Result<P, String> + Send + 'static,
{
    services::quiet_iceoryx2();
    services::check_instance(&cfg.instance)?;
    let name = node_name(&cfg.instance);
    let node = NodeBuilder::new()
        .name(&NodeName::new(&name).map_err(ice(format!("node name `{name}`")))?)
        .create::<S>()
        .map_err(ice("creating the daemon's node"))?;
    // A daemon killed before left its node and ports behind: remove them, or clients would
    // keep delivering to (and waiting on) the dead one.
    let swept = sweep(&node)?;
    info!(
        instance = cfg.instance,
        dead_nodes_removed = swept.removed,
        failed = swept.failed,
        "starting"
    );
    if swept.live_daemon {
        return Err(IpcError::AlreadyServed(cfg.instance.clone()));
    }
    let svc = Services::create(
        &node,
        &cfg.instance,
        Limits {
            max_clients: cfg.max_clients,
            requests_per_client: cfg.requests_per_client,
        },
    )?;
    let stale = svc.plan.dynamic_config().number_of_servers();
    if stale > 0 {
        warn!(
            servers = stale,
            "the plan service lists a server of no live daemon (its node could not be removed)"
        );
    }

    let queue: Arc<Queue<PlanJob, Feedback>> = Arc::new(Queue::new(cfg.queue, cfg.feedback_queue));
    let (ready_tx, ready_rx) = mpsc::sync_channel::<Result<Vec<Domain>, String>>(1);
    let worker_answer = Answer::new(&svc)?;
    let worker = {
        let queue = queue.clone();
        std::thread::Builder::new()
            .name("planner".into())
            .spawn(move || planner_thread(open, &queue, &worker_answer, ready_tx))
            .map_err(|e| IpcError::Planner(format!("cannot start the planner thread: {e}")))?
    };
    let domains = match ready_rx.recv() {
        Ok(Ok(d)) => d,
        Ok(Err(e)) => {
            let _ = worker.join();
            return Err(IpcError::Planner(e));
        }
        Err(_) => {
            let _ = worker.join();
            return Err(IpcError::PlannerLost);
        }
    };

    let server: Server<S, PlanRequest, (), PlanResponse, ()> = svc
        .plan
        .server_builder()
        .backpressure_strategy(iceoryx2::prelude::BackpressureStrategy::DiscardData)
        .create()
        .map_err(ice("creating the plan server"))?;
    let feedback: Subscriber<S, Feedback, ()> = svc
        .feedback
        .subscriber_builder()
        .create()
        .map_err(ice("creating the feedback subscriber"))?;
    let listener = svc
        .daemon
        .listener_builder()
        .create()
        .map_err(ice("creating the daemon listener"))?;
    let answer = Answer::new(&svc)?;
    info!(
        instance = cfg.instance,
        domains = domains
            .iter()
            .map(|d| d.name.as_str())
            .collect::<Vec<_>>()
            .join(","),
        queue = cfg.queue,
        max_clients = cfg.max_clients,
        "serving"
    );

    let waitset = WaitSetBuilder::new()
        .create::<S>()
        .map_err(ice("creating the wait set"))?;
    let woken = waitset
        .attach_notification(&listener)
        .map_err(ice("attaching the daemon listener"))?;
    let sweep = waitset
        .attach_interval(Duration::from_secs(cfg.cleanup_interval_s))
        .map_err(ice("attaching the sweep interval"))?;

    let mut summary = Summary::default();
    let mut failure = None;
    let result = waitset.wait_and_process(|id| {
        let step = if id.has_event_from(&woken) {
            // Consume the wake-ups, then take everything waiting (one wake-up may stand for
            // several requests).
            listener
                .try_wait(|_| {})
                .map_err(ice("reading the daemon listener"))
                .and_then(|_| take_feedback(&feedback, &queue, &answer))
                .and_then(|_| take_requests(&server, &queue, &answer, &domains, &mut summary))
        } else if id.has_event_from(&sweep) {
            let c = node.try_cleanup_dead_nodes();
            if c.cleanups > 0 {
                info!(dead_nodes_removed = c.cleanups, "swept dead clients");
            }
            Ok(())
        } else {
            Ok(())
        };
        match step {
            Ok(()) if !worker.is_finished() => CallbackProgression::Continue,
            Ok(()) => {
                failure = Some(IpcError::PlannerLost);
                CallbackProgression::Stop
            }
            Err(e) => {
                failure = Some(e);
                CallbackProgression::Stop
            }
        }
    });
    match &result {
        // The WaitSet reports either signal as an interrupt when it cuts its sleep short.
        Ok(WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt) => {
            info!("SIGTERM or SIGINT: stopping")
        }
        Ok(r) => debug!(?r, "wait set returned"),
        Err(e) => warn!(?e, "wait set failed"),
    }
    queue.close();
    let worked = worker.join().map_err(|_| IpcError::PlannerLost)?;
    if let Some(e) = failure {
        return Err(e);
    }
    result.map_err(ice("waiting for events"))?;
    let w = worked?;
    summary.planned = w.planned;
    summary.feedback_applied = w.feedback_applied;
    info!(?summary, "stopped");
    Ok(summary)
}

/// The iceoryx2 node name of the daemon serving `instance`: a starting daemon recognizes a
/// live one of its instance by it.
pub fn node_name(instance: &str) -> String {
    format!("nesypr-serve/{instance}")
}

/// How long start-up waits for another process that is removing the same dead node.
const STALE_WAIT: Duration = Duration::from_secs(5);

/// What the start-up sweep of the machine's iceoryx2 nodes found.
#[derive(Debug, Default)]
struct Swept {
    removed: u64,
    failed: u64,
    live_daemon: bool,
}

/// Walks every iceoryx2 node of the machine (`Node::list`): removes the stale resources of
/// each dead one (its ports leave the services), waiting up to `STALE_WAIT` where another
/// process is already removing it (iceoryx2's own sweep at node creation gives up at once
/// then, leaving the dead daemon's server listed); and tells whether another live node has
/// this daemon's name, i.e. a daemon serves the instance already.
fn sweep(node: &Node<S>) -> Result<Swept, IpcError> {
    let mut s = Swept::default();
    Node::<S>::list(node.config(), |state| {
        match state {
            NodeState::Alive(v) => {
                let same_name = v
                    .details()
                    .as_ref()
                    .is_some_and(|d| d.name() == node.name());
                s.live_daemon |= same_name && v.id() != node.id();
            }
            NodeState::Dead(d) => {
                let id = *d.id();
                match d.blocking_remove_stale_resources(STALE_WAIT) {
                    Ok(()) => s.removed += 1,
                    Err(e) => {
                        warn!(node = ?id, error = ?e, "cannot remove a dead node");
                        s.failed += 1;
                    }
                }
            }
            NodeState::Inaccessible(_) | NodeState::Undefined(_) => {}
        }
        CallbackProgression::Continue
    })
    .map_err(ice("listing the iceoryx2 nodes"))?;
    Ok(s)
}

fn take_requests(
    server: &Server<S, PlanRequest, (), PlanResponse, ()>,
    queue: &Queue<PlanJob, Feedback>,
    answer: &Answer,
    domains: &[Domain],
    summary: &mut Summary,
) -> Result<(), IpcError> {
    loop {
        let active = match server.receive() {
            Ok(Some(a)) => a,
            Ok(None) => break,
            // A client's next request while the planner thread still holds its last one:
            // taken when that one is released (`Answer::released`).
            Err(iceoryx2::port::ReceiveError::ExceedsMaxBorrows) => break,
            Err(e) => return Err(ice("receiving a request")(e)),
        };
        let received = Instant::now();
        let checked = Sections::of(active.payload()).and_then(|s| {
            let (i, d) = s.domain_in(domains)?;
            Ok((s.task_id, i, s.problem(d)?))
        });
        match checked {
            Ok((task_id, domain, problem)) => {
                let job = PlanJob {
                    active,
                    task_id,
                    domain,
                    problem,
                    received,
                };
                if let Err(job) = queue.push_plan(job) {
                    summary.busy += 1;
                    debug!(task = job.task_id, "busy");
                    answer.refuse(
                        &job.active,
                        received,
                        Status::Busy,
                        "the daemon's queue is full, send it again later",
                    )?;
                }
            }
            Err(e) => {
                summary.refused += 1;
                warn!(task = active.payload().task_id, error = %e, "request refused");
                answer.refuse(&active, received, e.status(), &e.to_string())?;
            }
        }
    }
    Ok(())
}

fn take_feedback(
    sub: &Subscriber<S, Feedback, ()>,
    queue: &Queue<PlanJob, Feedback>,
    answer: &Answer,
) -> Result<(), IpcError> {
    while let Some(s) = sub.receive().map_err(ice("receiving feedback"))? {
        if let Err(f) = queue.push_feedback(*s) {
            answer.ack(f.task_id, AckStatus::Busy, 0)?;
        }
    }
    Ok(())
}

/// What the planner thread did.
struct Worked {
    planned: u64,
    feedback_applied: u64,
}

fn planner_thread<P, F>(
    open: F,
    queue: &Queue<PlanJob, Feedback>,
    answer: &Answer,
    ready: mpsc::SyncSender<Result<Vec<Domain>, String>>,
) -> Result<Worked, IpcError>
where
    P: Planner,
    F: FnOnce() -> Result<P, String>,
{
    let t0 = Instant::now();
    let mut planner = match open() {
        Ok(p) => p,
        Err(e) => {
            let _ = ready.send(Err(e.clone()));
            return Err(IpcError::Planner(e));
        }
    };
    info!(load_s = t0.elapsed().as_secs_f64(), "planner ready");
    if ready.send(Ok(planner.domains().to_vec())).is_err() {
        return Err(IpcError::PlannerLost);
    }
    let mut w = Worked {
        planned: 0,
        feedback_applied: 0,
    };
    while let Some(job) = queue.next() {
        match job {
            Job::Feedback(f) => {
                let (status, seq) = match planner.feedback(f.task_id, f.success != 0) {
                    Ok(Some(seq)) => {
                        w.feedback_applied += 1;
                        (AckStatus::Applied, seq)
                    }
                    Ok(None) => (AckStatus::UnknownTask, 0),
                    Err(e) => {
                        warn!(task = f.task_id, error = e, "feedback failed");
                        (AckStatus::Failed, 0)
                    }
                };
                debug!(
                    task = f.task_id,
                    success = f.success,
                    ?status,
                    seq,
                    "feedback"
                );
                answer.ack(f.task_id, status, seq)?;
            }
            Job::Plan(j) => {
                let queued = j.received.elapsed();
                let outcome = planner.plan(j.task_id, j.domain, &j.problem);
                w.planned += 1;
                match outcome {
                    Ok(p) => {
                        answer.respond(&j.active, j.received, |r| fill_planned(r, &p, queued))?
                    }
                    Err(e) => {
                        warn!(task = j.task_id, error = e, "planning failed");
                        answer.refuse(&j.active, j.received, Status::Failed, &e)?;
                    }
                }
                drop(j);
                answer
                    .released
                    .notify_with_custom_event_id(REQUEST_SENT)
                    .map_err(ice("waking the IPC thread"))?;
            }
            Job::Refuse(j) => {
                answer.refuse(
                    &j.active,
                    j.received,
                    Status::ShuttingDown,
                    "the daemon is stopping",
                )?;
            }
        }
    }
    drop(planner);
    Ok(w)
}

fn fill_planned(r: &mut PlanResponse, p: &Planned, queued: Duration) {
    r.status = Status::Planned as u32;
    let mut len = 0usize;
    let mut written = 0u32;
    for a in &p.actions {
        // A plan longer than the text field is cut at an action boundary; `actions` counts
        // the actions sent.
        match put("plan", &mut r.text[len..], a) {
            Ok(n) if len + (n as usize) < r.text.len() => {
                len += n as usize;
                r.text[len] = b'\n';
                len += 1;
                written += 1;
            }
            _ => break,
        }
    }
    r.text_len = len as u32;
    r.actions = written;
    r.tokens_in = p.tokens_in as u32;
    r.tokens_out = p.tokens_out as u32;
    r.steps_applicable = p.steps_applicable as u32;
    r.goals_met = p.goals_met as u32;
    r.goals_total = p.goals_total as u32;
    r.goal_reached = p.goal_reached as u32;
    r.queued_ns = queued.as_nanos() as u64;
    r.prefill_ns = p.prefill.as_nanos() as u64;
    r.reconstruct_ns = p.reconstruct.as_nanos() as u64;
    r.decode_ns = p.decode.as_nanos() as u64;
}
