//! Optimal plan lengths for SPL, from our planner's A* with LM-cut, cached in the committed
//! `eval/optimal.json` so that an evaluation never re-plans. `None` marks a problem proven
//! unsolvable: the suites leave those out (minecraft's test split keeps 389 of 400).

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::EvalError;
use crate::pddl::{Domain, GroundTask, Problem};
use crate::planner::{self, Status};

/// Where the cache is committed, relative to the repository root.
pub const OPTIMAL_FILE: &str = "eval/optimal.json";

/// Asset-relative problem path → optimal length (`None`: unsolvable).
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct Optimal {
    pub planner: String,
    pub lengths: BTreeMap<String, Option<usize>>,
}

impl Optimal {
    pub fn read(path: &Path) -> Result<Optimal, EvalError> {
        let text = std::fs::read_to_string(path).map_err(|source| EvalError::Io {
            path: path.into(),
            source,
        })?;
        serde_json::from_str(&text).map_err(|e| EvalError::Json {
            path: path.into(),
            msg: e.to_string(),
        })
    }

    /// The cached length of `task`; an uncached task is an error naming the fix.
    pub fn length(&self, task: &str) -> Result<Option<usize>, EvalError> {
        self.lengths
            .get(task)
            .copied()
            .ok_or_else(|| EvalError::Uncached(task.into()))
    }

    /// Solves every problem of `tasks` (asset-relative) optimally with `domain`, calling
    /// `on_task` after each. A search that ends without a proof (time or state bound) is
    /// an error: the cache holds only exact lengths.
    pub fn compute(
        &mut self,
        domain_file: &str,
        tasks: &[String],
        on_task: &mut dyn FnMut(&str, Option<usize>),
    ) -> Result<(), EvalError> {
        self.planner = "nesypr planner: A* with LM-cut (planner::Config::optimal())".into();
        let dir = crate::assets::dir();
        let domain = Domain::from_file(&dir.join(domain_file)).map_err(EvalError::pddl)?;
        for t in tasks {
            let p = Problem::from_file(&dir.join(t), &domain).map_err(EvalError::pddl)?;
            let task = GroundTask::new(&domain, &p).map_err(EvalError::pddl)?;
            let r = planner::search(&task, &planner::Config::optimal())
                .map_err(|e| EvalError::Planner(e.to_string()))?;
            let len = match r.status {
                Status::Solved => Some(r.plan.len()),
                Status::Unsolvable => None,
                s => {
                    return Err(EvalError::Planner(format!(
                        "{t}: optimal search ended: {s}"
                    )));
                }
            };
            self.lengths.insert(t.clone(), len);
            on_task(t, len);
        }
        Ok(())
    }

    pub fn write(&self, path: &Path) -> Result<(), EvalError> {
        super::report::write_json(path, self)
    }
}
