//! The plans waiting for feedback: feedback names a task id and arrives after the plan ran
//! (seconds later, from the executor), so the R+ and R- built for that plan are kept until
//! then, in a fixed number of preallocated places.

use super::{Reconstruction, Shape};

/// A task as feedback names it (the id a plan request carried).
pub type TaskId = u64;

/// Reconstructions of planned tasks, keyed by task id. When full, remembering another task
/// forgets the one remembered longest ago (its late feedback then finds nothing).
pub struct Pending {
    tasks: Box<[Option<TaskId>]>,
    plans: Box<[Reconstruction]>,
    next: usize,
}

impl Pending {
    /// Room for `capacity` (at least 1) tasks of this shape.
    pub fn new(shape: &Shape, capacity: usize) -> Self {
        let capacity = capacity.max(1);
        Self {
            tasks: vec![None; capacity].into_boxed_slice(),
            plans: (0..capacity).map(|_| Reconstruction::new(shape)).collect(),
            next: 0,
        }
    }

    /// Keeps a copy of `plan` for `task`, replacing what an earlier plan of it left.
    pub fn remember(&mut self, task: TaskId, plan: &Reconstruction) {
        let place = self.find(task).unwrap_or_else(|| {
            let p = self.next;
            self.next = (p + 1) % self.tasks.len();
            p
        });
        self.tasks[place] = Some(task);
        self.plans[place].copy_from(plan);
    }

    /// The reconstruction of `task`, forgotten here: feedback for a task applies once.
    pub fn take(&mut self, task: TaskId) -> Option<&Reconstruction> {
        let place = self.find(task)?;
        self.tasks[place] = None;
        Some(&self.plans[place])
    }

    fn find(&self, task: TaskId) -> Option<usize> {
        self.tasks.iter().position(|t| *t == Some(task))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bank::{Banks, Gram, Outcome, Polarity};

    fn shape() -> Shape {
        Shape {
            units: 2,
            unit_dim: 1,
            chunks: 1,
            slots: 1,
            layers: 1,
            capacity_plus: 4,
            capacity_minus: 4,
        }
    }

    #[test]
    fn feedback_by_task_id_applies_once_and_old_tasks_are_forgotten() {
        let gram = Gram::from_book(&[1.0, -1.0], 2, 1).unwrap();
        let mut banks = Banks::in_memory(shape(), gram, 0.95).unwrap();
        let mut pending = Pending::new(&shape(), 2);
        let mut plan = Reconstruction::new(&shape());
        for (task, unit) in [(10, 0u8), (11, 1), (12, 1)] {
            banks.reconstruct(&[unit], &mut plan).unwrap();
            pending.remember(task, &plan);
        }
        assert!(pending.take(10).is_none(), "task 10 was pushed out by 12");
        let plan11 = pending.take(11).unwrap();
        assert_eq!(plan11.procedure(Polarity::Minus), &[1]);
        banks.feedback(Outcome::Failure, plan11).unwrap();
        assert!(pending.take(11).is_none());
        assert_eq!(
            banks.entries(0, Polarity::Minus).collect::<Vec<_>>(),
            [&[1u8][..]]
        );
    }
}
