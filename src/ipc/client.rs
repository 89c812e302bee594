//! The Rust client of the daemon: what a perception process uses to ask for plans and an
//! executor to report how they went. One `Client` is one iceoryx2 node of the calling
//! process, used from one thread; it sleeps on the `<instance>/clients` event while it waits,
//! never polls.

use std::time::{Duration, Instant};

use iceoryx2::node::{Node, NodeBuilder};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::{BackpressureStrategy, ipc};

use crate::pddl::Problem;

use super::IpcError;
use super::payload::{
    AckStatus, Feedback, FeedbackAck, PlanRequest, PlanResponse, Status, zero_in_place,
};
use super::services::{FEEDBACK_SENT, REQUEST_SENT, Services, ice};

type S = ipc::Service;

/// The daemon's answer to one request, copied out of shared memory.
#[derive(Debug, Clone)]
pub struct Reply {
    pub task_id: u64,
    pub status: Status,
    /// The plan (one action per line) when `status` is `Planned`, else why not.
    pub text: String,
    pub actions: usize,
    pub tokens_in: usize,
    pub tokens_out: usize,
    pub steps_applicable: usize,
    pub goals_met: usize,
    pub goals_total: usize,
    pub goal_reached: bool,
    pub queued: Duration,
    pub prefill: Duration,
    pub reconstruct: Duration,
    pub decode: Duration,
    /// Receipt to answer, inside the daemon.
    pub handled: Duration,
    /// Send to receipt, in this client: `round_trip - handled` is the IPC cost.
    pub round_trip: Duration,
}

impl Reply {
    /// The plan's actions, `name arg ...` each.
    pub fn plan(&self) -> impl Iterator<Item = &str> {
        self.text.lines().filter(|_| self.status == Status::Planned)
    }

    fn of(r: &PlanResponse, round_trip: Duration) -> Result<Self, IpcError> {
        let ns = Duration::from_nanos;
        Ok(Reply {
            task_id: r.task_id,
            status: Status::from_u32(r.status).ok_or(IpcError::UnknownStatus(r.status))?,
            text: r.text().into_owned(),
            actions: r.actions as usize,
            tokens_in: r.tokens_in as usize,
            tokens_out: r.tokens_out as usize,
            steps_applicable: r.steps_applicable as usize,
            goals_met: r.goals_met as usize,
            goals_total: r.goals_total as usize,
            goal_reached: r.goal_reached != 0,
            queued: ns(r.queued_ns),
            prefill: ns(r.prefill_ns),
            reconstruct: ns(r.reconstruct_ns),
            decode: ns(r.decode_ns),
            handled: ns(r.handled_ns),
            round_trip,
        })
    }
}

/// A task as a request carries it: the domain's name and the problem's sections as PDDL
/// text. Built once, sent any number of times.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Task {
    pub domain: String,
    pub objects: String,
    pub init: String,
    pub goal: String,
}

impl Task {
    /// The sections of a parsed problem, printed back as PDDL.
    pub fn of(problem: &Problem) -> Self {
        let objects = problem
            .objects
            .iter()
            .map(|o| format!("{} - {}", o.name, o.ty))
            .collect::<Vec<_>>()
            .join("\n");
        let init = problem
            .init
            .iter()
            .map(|f| f.to_string())
            .chain(
                problem
                    .numeric_init
                    .iter()
                    .map(|(f, v)| format!("(= {f} {v})")),
            )
            .collect::<Vec<_>>()
            .join("\n");
        Task {
            domain: problem.domain.clone(),
            objects,
            init,
            goal: problem.goal.to_string(),
        }
    }
}

/// The daemon's acknowledgement of one feedback.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Ack {
    pub task_id: u64,
    pub status: AckStatus,
    /// The bank event that holds it (when `Applied`).
    pub seq: u64,
}

/// What one look at a request in flight found.
#[derive(Debug, PartialEq, Eq)]
pub enum Look<T> {
    Answered(T),
    /// No answer yet, the server still holds the request.
    Waiting,
    /// No answer, and the server let go of the request (it died or stopped).
    Gone,
}

/// One look at a request in flight, given its `PendingResponse::is_connected` and `receive`.
/// `is_connected` is read *first*: iceoryx2 0.10 disconnects a request as soon as the server
/// drops it, which the daemon does right after sending the answer, so read the other way
/// round an answer that lands between the two reads would be taken for a vanished daemon
/// (tests/ipc_iceoryx2.rs drives that interleaving with a server process).
pub fn look<T, E>(
    is_connected: impl FnOnce() -> bool,
    receive: impl FnOnce() -> Result<Option<T>, E>,
) -> Result<Look<T>, E> {
    let connected = is_connected();
    Ok(match receive()? {
        Some(answer) => Look::Answered(answer),
        None if connected => Look::Waiting,
        None => Look::Gone,
    })
}

/// A connection to one daemon instance.
pub struct Client {
    /// Owns the ports below (kept alive with them).
    _node: Node<S>,
    plan: iceoryx2::port::client::Client<S, PlanRequest, (), PlanResponse, ()>,
    feedback: Publisher<S, Feedback, ()>,
    acks: Subscriber<S, FeedbackAck, ()>,
    daemon: Notifier<S>,
    woken: Listener<S>,
    next_task: u64,
}

/// Longest single sleep while waiting, so that a vanished daemon is noticed.
const SLICE: Duration = Duration::from_millis(200);

impl Client {
    /// Connects to the daemon serving `instance`; `IpcError::NoDaemon` if none does.
    pub fn connect(instance: &str) -> Result<Self, IpcError> {
        super::services::quiet_iceoryx2();
        let node = NodeBuilder::new()
            .create::<S>()
            .map_err(ice("creating the client's node"))?;
        let svc = Services::open(&node, instance)?;
        let plan = svc
            .plan
            .client_builder()
            // A dead daemon's full buffer must not stall us until it is cleaned up.
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .create()
            .map_err(ice("creating the plan client"))?;
        let feedback = svc
            .feedback
            .publisher_builder()
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .create()
            .map_err(ice("creating the feedback publisher"))?;
        let acks = svc
            .ack
            .subscriber_builder()
            .create()
            .map_err(ice("creating the acknowledgement subscriber"))?;
        let daemon = svc
            .daemon
            .notifier_builder()
            .create()
            .map_err(ice("creating the daemon notifier"))?;
        let woken = svc
            .clients
            .listener_builder()
            .create()
            .map_err(ice("creating the client listener"))?;
        Ok(Client {
            _node: node,
            plan,
            feedback,
            acks,
            daemon,
            woken,
            next_task: 0,
        })
    }

    /// `connect`, retrying while no daemon serves the instance yet, for at most `timeout`.
    pub fn connect_wait(instance: &str, timeout: Duration) -> Result<Self, IpcError> {
        let t0 = Instant::now();
        loop {
            match Self::connect(instance) {
                Err(IpcError::NoDaemon(_)) if t0.elapsed() < timeout => {
                    std::thread::sleep(Duration::from_millis(50))
                }
                r => return r,
            }
        }
    }

    /// A task id no other client of this machine generates: the process id in the high 32
    /// bits, a counter in the low 32.
    pub fn new_task_id(&mut self) -> u64 {
        self.next_task += 1;
        ((std::process::id() as u64) << 32) | (self.next_task & 0xffff_ffff)
    }

    /// Asks for a plan of `task` under the id `task_id` and waits at most `timeout` for it.
    pub fn plan(&self, task_id: u64, task: &Task, timeout: Duration) -> Result<Reply, IpcError> {
        self.request_with(
            |r| r.fill(task_id, &task.domain, &task.objects, &task.init, &task.goal),
            timeout,
        )
    }

    /// Sends a request written in place by `fill` (on a zeroed payload) and waits at most
    /// `timeout` for its answer: for callers that build the payload themselves.
    pub fn request_with<E>(
        &self,
        fill: impl FnOnce(&mut PlanRequest) -> Result<(), E>,
        timeout: Duration,
    ) -> Result<Reply, IpcError>
    where
        IpcError: From<E>,
    {
        let mut req = self.plan.loan_uninit().map_err(ice("loaning a request"))?;
        fill(zero_in_place(req.payload_mut()))?;
        // SAFETY: zero_in_place initialized the payload.
        let req = unsafe { req.assume_init() };
        let t0 = Instant::now();
        let pending = req.send().map_err(ice("sending a request"))?;
        self.daemon
            .notify_with_custom_event_id(REQUEST_SENT)
            .map_err(ice("waking the daemon"))?;
        loop {
            match look(
                || pending.is_connected(),
                || pending.receive().map_err(ice("receiving a response")),
            )? {
                Look::Answered(r) => return Reply::of(&r, t0.elapsed()),
                Look::Waiting => self.sleep(t0, timeout)?,
                Look::Gone => return Err(IpcError::Disconnected),
            }
        }
    }

    /// Reports how task `task_id` went and waits at most `timeout` for the daemon's
    /// acknowledgement. `AckStatus::Applied` means the banks hold it on disk.
    pub fn feedback(
        &self,
        task_id: u64,
        success: bool,
        timeout: Duration,
    ) -> Result<Ack, IpcError> {
        // Attach to the daemon's acknowledgement publisher before sending: a subscriber that
        // has not updated its connections misses what is published meanwhile.
        self.acks
            .update_connections()
            .map_err(ice("connecting to the acknowledgements"))?;
        while self
            .acks
            .receive()
            .map_err(ice("reading old acknowledgements"))?
            .is_some()
        {}
        let delivered = self
            .feedback
            .send_copy(Feedback {
                task_id,
                success: success as u32,
                _reserved: 0,
            })
            .map_err(ice("publishing feedback"))?;
        if delivered == 0 {
            return Err(IpcError::NotDelivered);
        }
        self.daemon
            .notify_with_custom_event_id(FEEDBACK_SENT)
            .map_err(ice("waking the daemon"))?;
        let t0 = Instant::now();
        loop {
            while let Some(a) = self
                .acks
                .receive()
                .map_err(ice("receiving an acknowledgement"))?
            {
                if a.task_id == task_id {
                    let status =
                        AckStatus::from_u32(a.status).ok_or(IpcError::UnknownStatus(a.status))?;
                    return Ok(Ack {
                        task_id,
                        status,
                        seq: a.seq,
                    });
                }
            }
            self.sleep(t0, timeout)?;
        }
    }

    /// Sleeps on the clients' event until woken, a slice passes, or `timeout` since `t0`.
    fn sleep(&self, t0: Instant, timeout: Duration) -> Result<(), IpcError> {
        let left = timeout.saturating_sub(t0.elapsed());
        if left.is_zero() {
            return Err(IpcError::Timeout(timeout));
        }
        self.woken
            .timed_wait(|_| {}, left.min(SLICE))
            .map_err(ice("waiting for the daemon"))?;
        Ok(())
    }
}
