//! `nesypr serve`: the planning daemon on iceoryx2 shared memory (DESIGN.md D9), and the
//! client API that perception and executor processes use to talk to it (docs/ipc.md).
//!
//! | file | what |
//! | --- | --- |
//! | `payload.rs` | the `#[repr(C)]` request, response, feedback and acknowledgement, with their limits |
//! | `services.rs` | the instance's services, events and their limits |
//! | `request.rs` | a request's sections → a checked PDDL `Problem` |
//! | `queue.rs` | the bounded hand-over between the IPC thread and the planner thread |
//! | `config.rs` | the daemon's config file |
//! | `daemon.rs` | the daemon: start-up, IPC loop, planner thread, shutdown |
//! | `bundles.rs` | the daemon's planner: the served bundles' runtimes and their bank files |
//! | `client.rs` | the Rust client: plan requests and feedback, waiting on events |
//! | `perception.rs` | `nesypr client`: problem files → requests, plans printed, simulated, fed back |

pub mod bundles;
pub mod client;
pub mod config;
pub mod daemon;
pub mod payload;
pub mod perception;
pub mod queue;
pub mod request;
pub mod services;

use std::path::PathBuf;

pub use client::{Ack, Client, Reply, Task};
pub use config::DaemonConfig;
pub use daemon::{Planned, Planner, serve};
pub use payload::{AckStatus, Status};

/// Everything that can go wrong in the daemon or a client, naming what was being done.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {msg}")]
    Config { path: PathBuf, msg: String },
    #[error(
        "instance name `{0}` is not a plain word, expected letters, digits, `-` or `_` (at most 64)"
    )]
    Instance(String),
    #[error("{what}: iceoryx2 error {error}")]
    Iceoryx { what: String, error: String },
    #[error("no daemon serves instance `{0}` (start `nesypr serve` with that instance first)")]
    NoDaemon(String),
    #[error(
        "instance `{0}` is already served by a running daemon (stop it, or use another instance)"
    )]
    AlreadyServed(String),
    #[error(transparent)]
    Pddl(#[from] crate::pddl::ParseError),
    #[error(transparent)]
    Ground(#[from] crate::pddl::GroundError),
    #[error("the planner failed to start: {0}")]
    Planner(String),
    #[error("the planner thread stopped unexpectedly")]
    PlannerLost,
    #[error("request too big: {0}")]
    TooLong(#[from] payload::TooLong),
    #[error("no answer from the daemon within {0:?} (is it still running?)")]
    Timeout(std::time::Duration),
    #[error(
        "the daemon went away before answering (it stopped or crashed; send again once it is back)"
    )]
    Disconnected,
    #[error("the daemon sent status {0}, which this client does not know (version mismatch?)")]
    UnknownStatus(u32),
    #[error("the feedback reached no daemon (it is not running, or its buffer is full)")]
    NotDelivered,
}
