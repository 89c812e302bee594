//! The successor generator: the operators applicable in a state, without scanning every
//! operator. Each operator is filed under one fact of its positive precondition, so a
//! state only looks at the operators filed under the facts it holds (and the few with no
//! positive precondition).

use super::relaxed::csr;
use super::relevance::Relevance;
use crate::pddl::{GroundTask, State};

pub struct Successors {
    /// Operators filed under fact `f`: `ops[start[f]..start[f + 1]]`.
    start: Vec<u32>,
    ops: Vec<u32>,
    /// Operators with no positive precondition fact: checked in every state.
    unfiled: Vec<u32>,
}

impl Successors {
    /// The generator of the operators `rel` keeps.
    pub fn new(task: &GroundTask, rel: &Relevance) -> Self {
        let kept = || {
            let ops = task.operators.iter().enumerate();
            ops.filter(|&(i, _)| rel.relevant(i as u32))
        };
        let filed = kept().filter_map(|(i, o)| o.pre.pos.first().map(|&f| (f, i as u32)));
        let (start, ops) = csr(task.facts.len(), filed);
        let unfiled = kept()
            .filter(|(_, o)| o.pre.pos.is_empty())
            .map(|(i, _)| i as u32)
            .collect();
        Successors {
            start,
            ops,
            unfiled,
        }
    }

    /// Fills `out` with the operators applicable in `s`, ascending.
    pub fn applicable(&self, task: &GroundTask, s: &State, out: &mut Vec<u32>) {
        out.clear();
        for f in s.facts() {
            let ops =
                &self.ops[self.start[f as usize] as usize..self.start[f as usize + 1] as usize];
            out.extend(
                ops.iter()
                    .filter(|&&o| task.operators[o as usize].applicable(s)),
            );
        }
        out.extend(
            self.unfiled
                .iter()
                .filter(|&&o| task.operators[o as usize].applicable(s)),
        );
        out.sort_unstable();
    }
}
