//! The successor generator: the operators applicable in a state, without scanning every
//! operator. Each operator is filed under one fact of its positive precondition, so a
//! state only looks at the operators filed under the facts it holds (and the few with no
//! positive precondition).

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
        let n = task.facts.len();
        let mut start = vec![0u32; n + 1];
        let mut unfiled = vec![];
        let kept = || {
            let ops = task.operators.iter().enumerate();
            ops.filter(|&(i, _)| rel.relevant(i as u32))
        };
        for (i, o) in kept() {
            match o.pre.pos.first() {
                Some(&f) => start[f as usize + 1] += 1,
                None => unfiled.push(i as u32),
            }
        }
        for f in 0..n {
            start[f + 1] += start[f];
        }
        let mut fill = start.clone();
        let mut ops = vec![0u32; start[n] as usize];
        for (i, o) in kept() {
            if let Some(&f) = o.pre.pos.first() {
                ops[fill[f as usize] as usize] = i as u32;
                fill[f as usize] += 1;
            }
        }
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
