//! The planner's errors: a configuration it cannot run. Search outcomes (unsolvable,
//! timeout, memory limit) are not errors but `Status` values.

#[derive(Debug, thiserror::Error)]
pub enum PlannerError {
    #[error("weighted A* needs a weight of at least 1, found 0")]
    Weight,
    #[error("unknown {what} `{name}`, expected one of: {known}")]
    UnknownName {
        what: &'static str,
        name: String,
        known: &'static str,
    },
}
