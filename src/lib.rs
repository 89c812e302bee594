//! nesypr: an embedded runtime for LM-based robot planning (NeSyPr).
//!
//! Data flows one way through the modules:
//! PDDL (`pddl`) → grounded task → prompt → model (`model`) → decoder → plan →
//! feedback → banks. Each module owns one step; `main.rs` only wires them to the CLI.

pub mod assets;
pub mod bank;
pub mod bundle;
pub mod decode;
pub mod eval;
pub mod ipc;
pub mod memory;
pub mod model;
pub mod pddl;
pub mod planner;
pub mod prompt;
pub mod runtime;
pub mod train;
