//! `nesypr eval`: the paper's continual evaluation (§5, App. B). Seeded task sequences
//! (`suite`), agents behind one trait (`agent`: NeSyPr's runtime, the symbolic planner),
//! open- and closed-loop drivers on our simulator (`drive`), the paper's metrics as pure
//! functions (`metrics`), optimal lengths for SPL from a committed cache (`optimal`), and
//! the recorded results: JSON, Markdown beside the paper's numbers, the CSR plot
//! (`report`). `run` ties them together for one suite and configuration.

pub mod agent;
pub mod drive;
pub mod metrics;
pub mod optimal;
pub mod report;
pub mod run;
pub mod suite;

use std::path::PathBuf;

pub use agent::{Agent, PlannerAgent, Proposal, RuntimeAgent};
pub use metrics::{MeanStd, Metrics, PhaseMetrics, TaskRecord};
pub use run::{AgentArgs, AgentSpec, EvalOptions, Finished, RunResult, Schedule, run, run_batch};
pub use suite::{Loop, SUITES, Suite, VhSplit};

/// Everything that can stop an evaluation.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("unknown {what} '{name}' (known: {known})")]
    Unknown {
        what: &'static str,
        name: String,
        known: String,
    },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {msg}")]
    Json { path: PathBuf, msg: String },
    #[error(
        "{0} has no cached optimal length in eval/optimal.json: run `nesypr eval --refresh-cache`"
    )]
    Uncached(String),
    #[error("{0}")]
    Pddl(String),
    #[error("planner: {0}")]
    Planner(String),
    #[error("VirtualHome split: {0}")]
    Split(String),
    #[error("agent: {0}")]
    Agent(String),
    #[error("plot: {0}")]
    Plot(String),
    #[error("the batch's cutoff passed before the stream ended")]
    Cutoff,
    #[error(transparent)]
    Continual(#[from] metrics::ContinualError),
    #[error(transparent)]
    Train(#[from] crate::train::TrainError),
}

impl EvalError {
    fn pddl(e: impl std::fmt::Display) -> Self {
        EvalError::Pddl(e.to_string())
    }
}
