//! The daemon's iceoryx2 services (DESIGN.md D9), all named under one instance:
//!
//! | service | pattern | who sends | who receives |
//! | --- | --- | --- | --- |
//! | `<instance>/plan` | request-response `PlanRequest` → `PlanResponse` | clients | daemon |
//! | `<instance>/feedback` | publish-subscribe `Feedback` | executors | daemon |
//! | `<instance>/feedback/ack` | publish-subscribe `FeedbackAck` | daemon | executors |
//! | `<instance>/daemon` | event: `REQUEST_SENT`, `FEEDBACK_SENT` | clients | daemon |
//! | `<instance>/clients` | event: `RESPONSE_SENT`, `ACK_SENT` | daemon | clients |
//!
//! The daemon creates them with its limits (iceoryx2's defaults admit 2 publishers, 8
//! subscribers and 20 nodes per service, too few); clients only open them, so a client that
//! starts first cannot create a service with the defaults and lock the daemon out.
//! The overflow settings make sure no process waits on a dead one: requests and feedback are
//! never overwritten (a client may have only `requests_per_client` requests in flight, so the
//! daemon's buffers cannot fill), and no sender retries into a full buffer (a dead receiver's
//! buffer stays full until its node is cleaned up).

use std::fmt::Debug;

use iceoryx2::node::Node;
use iceoryx2::port::event_id::EventId;
use iceoryx2::prelude::IceoryxSend;
use iceoryx2::service::Service;
use iceoryx2::service::port_factory::{PortFactory, event, publish_subscribe, request_response};
use iceoryx2::service::service_name::ServiceName;

use super::IpcError;
use super::payload::{Feedback, FeedbackAck, PlanRequest, PlanResponse};

/// On `<instance>/daemon`: a client sent a plan request.
pub const REQUEST_SENT: EventId = EventId::new(1);
/// On `<instance>/daemon`: an executor published feedback.
pub const FEEDBACK_SENT: EventId = EventId::new(2);
/// On `<instance>/clients`: the daemon sent a response.
pub const RESPONSE_SENT: EventId = EventId::new(1);
/// On `<instance>/clients`: the daemon published a feedback acknowledgement.
pub const ACK_SENT: EventId = EventId::new(2);

/// Longest instance name.
pub const INSTANCE_MAX: usize = 64;

/// The plan service's port factory.
pub type PlanService<S> = request_response::PortFactory<S, PlanRequest, (), PlanResponse, ()>;
/// The feedback topic's port factory.
pub type FeedbackService<S> = publish_subscribe::PortFactory<S, Feedback, ()>;
/// The acknowledgement topic's port factory.
pub type AckService<S> = publish_subscribe::PortFactory<S, FeedbackAck, ()>;

/// An instance name is a plain word: letters, digits, `-`, `_`, at most `INSTANCE_MAX`.
pub fn check_instance(instance: &str) -> Result<(), IpcError> {
    let ok = !instance.is_empty()
        && instance.len() <= INSTANCE_MAX
        && instance
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_');
    if ok {
        Ok(())
    } else {
        Err(IpcError::Instance(instance.into()))
    }
}

/// iceoryx2 logs to the console on its own; keep only its errors (a missing config file
/// is a warning there, and our errors say what failed in our terms). `IOX2_LOG_LEVEL`
/// overrides it.
pub fn quiet_iceoryx2() {
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
}

/// Wraps an iceoryx2 error with what was being done.
pub(crate) fn ice<E: Debug>(what: impl Into<String>) -> impl FnOnce(E) -> IpcError {
    let what = what.into();
    move |e| IpcError::Iceoryx {
        what,
        error: format!("{e:?}"),
    }
}

fn name(instance: &str, leaf: &str) -> Result<ServiceName, IpcError> {
    let n = format!("{instance}/{leaf}");
    ServiceName::new(&n).map_err(ice(format!("service name `{n}`")))
}

/// The limits the daemon creates its services with (from its config).
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    pub max_clients: usize,
    pub requests_per_client: usize,
}

/// The five services of one instance.
pub struct Services<S: Service> {
    pub plan: PlanService<S>,
    pub feedback: FeedbackService<S>,
    pub ack: AckService<S>,
    pub daemon: event::PortFactory<S>,
    pub clients: event::PortFactory<S>,
}

/// Slack for a restarted daemon's ports while its dead predecessor's are not yet removed.
const RESTART_SLACK: usize = 1;

impl<S: Service> Services<S> {
    /// The daemon's side: opens the instance's services, creating any that is missing with
    /// `limits`. An existing service (kept alive by clients across a daemon restart) must
    /// satisfy `limits`, else the error says so.
    pub fn create(node: &Node<S>, instance: &str, limits: Limits) -> Result<Self, IpcError> {
        check_instance(instance)?;
        let n = limits.max_clients;
        let nodes = n + 2 + RESTART_SLACK;
        let plan = node
            .service_builder(&name(instance, "plan")?)
            .request_response::<PlanRequest, PlanResponse>()
            .enable_safe_overflow_for_requests(false)
            .enable_safe_overflow_for_responses(false)
            .max_active_requests_per_client(limits.requests_per_client)
            .max_response_buffer_size(1)
            .max_loaned_requests(limits.requests_per_client)
            .max_servers(1 + RESTART_SLACK)
            .max_clients(n)
            .max_nodes(nodes)
            .open_or_create()
            .map_err(ice(format!("creating {instance}/plan")))?;
        let feedback = node
            .service_builder(&name(instance, "feedback")?)
            .publish_subscribe::<Feedback>()
            .enable_safe_overflow(false)
            .subscriber_max_buffer_size(8)
            .history_size(0)
            .max_publishers(n)
            .max_subscribers(1 + RESTART_SLACK)
            .max_nodes(nodes)
            .open_or_create()
            .map_err(ice(format!("creating {instance}/feedback")))?;
        let ack = node
            .service_builder(&name(instance, "feedback/ack")?)
            .publish_subscribe::<FeedbackAck>()
            .enable_safe_overflow(true)
            .subscriber_max_buffer_size(16)
            .history_size(0)
            .max_publishers(1 + RESTART_SLACK)
            .max_subscribers(n)
            .max_nodes(nodes)
            .open_or_create()
            .map_err(ice(format!("creating {instance}/feedback/ack")))?;
        let event = |leaf: &str, notifiers: usize, listeners: usize| {
            node.service_builder(&name(instance, leaf)?)
                .event()
                .max_notifiers(notifiers)
                .max_listeners(listeners)
                .max_nodes(nodes)
                .open_or_create()
                .map_err(ice(format!("creating {instance}/{leaf}")))
        };
        let daemon = event("daemon", n + 2 * (1 + RESTART_SLACK), 1 + RESTART_SLACK)?;
        let clients = event("clients", 2 * (1 + RESTART_SLACK), n)?;
        Ok(Services {
            plan,
            feedback,
            ack,
            daemon,
            clients,
        })
    }

    /// A client's side: opens the services a running daemon created. `IpcError::NoDaemon`
    /// when the instance has none, or no daemon serves it yet (still loading) or any more.
    pub fn open(node: &Node<S>, instance: &str) -> Result<Self, IpcError> {
        check_instance(instance)?;
        let missing = || IpcError::NoDaemon(instance.into());
        use iceoryx2::service::builder::request_response::RequestResponseOpenError as R;
        let plan = match node
            .service_builder(&name(instance, "plan")?)
            .request_response::<PlanRequest, PlanResponse>()
            .open()
        {
            Err(R::DoesNotExist) => return Err(missing()),
            r => r.map_err(ice(format!("opening {instance}/plan")))?,
        };
        if plan.dynamic_config().number_of_servers() == 0 {
            return Err(missing());
        }
        let feedback = open_topic(node, instance, "feedback")?;
        let ack = open_topic(node, instance, "feedback/ack")?;
        let daemon = open_event(node, instance, "daemon")?;
        let clients = open_event(node, instance, "clients")?;
        Ok(Services {
            plan,
            feedback,
            ack,
            daemon,
            clients,
        })
    }
}

/// Opens a topic the daemon created; `IpcError::NoDaemon` if there is none.
fn open_topic<S: Service, T: Debug + IceoryxSend>(
    node: &Node<S>,
    instance: &str,
    leaf: &str,
) -> Result<publish_subscribe::PortFactory<S, T, ()>, IpcError> {
    use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError as E;
    match node
        .service_builder(&name(instance, leaf)?)
        .publish_subscribe::<T>()
        .open()
    {
        Err(E::DoesNotExist) => Err(IpcError::NoDaemon(instance.into())),
        r => r.map_err(ice(format!("opening {instance}/{leaf}"))),
    }
}

/// Opens an event service the daemon created; `IpcError::NoDaemon` if there is none.
fn open_event<S: Service>(
    node: &Node<S>,
    instance: &str,
    leaf: &str,
) -> Result<event::PortFactory<S>, IpcError> {
    use iceoryx2::service::builder::event::EventOpenError as E;
    match node.service_builder(&name(instance, leaf)?).event().open() {
        Err(E::DoesNotExist) => Err(IpcError::NoDaemon(instance.into())),
        r => r.map_err(ice(format!("opening {instance}/{leaf}"))),
    }
}
