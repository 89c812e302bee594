//! The PDDL engine: parse domains and problems (`parse`, into `ast`), ground them into a
//! search-ready task (`ground`, with bitset `State`s), simulate actions (`sim`) and read,
//! write and validate plans (`plan`). It never searches: `planner/` does, on `GroundTask`.

pub mod ast;
pub mod error;
pub mod ground;
mod lexer;
mod parse;
pub mod plan;
pub mod sim;
pub mod state;

pub use ast::{Domain, Problem};
pub use error::{GroundError, ParseError, PlanError, Pos};
pub use ground::{Cond, CondEffect, Condition, FactId, GroundAtom, GroundTask, ObjectId, Operator};
pub use plan::{Failure, Resolved, Step, StepFailure, Validation, parse_plan, read_plan};
pub use state::State;
