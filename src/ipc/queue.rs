//! The bounded hand-over between the daemon's two threads: the IPC thread pushes checked plan
//! requests and feedback, the planner thread takes them. Both queues have a fixed capacity
//! set at start; a push onto a full queue gives the item back (the IPC thread answers it
//! `Busy`), so the daemon's memory never grows with load.

use std::collections::VecDeque;
use std::sync::{Condvar, Mutex, MutexGuard};

/// What the planner thread does next.
#[derive(Debug, PartialEq, Eq)]
pub enum Job<P, F> {
    /// Apply this feedback (feedback goes first: the banks learn before the next plan).
    Feedback(F),
    /// Plan this request.
    Plan(P),
    /// The daemon is stopping: answer this request without planning it.
    Refuse(P),
}

struct Inner<P, F> {
    plans: VecDeque<P>,
    feedback: VecDeque<F>,
    closed: bool,
}

/// Two bounded FIFO queues under one lock, with a condition variable for the taker.
pub struct Queue<P, F> {
    inner: Mutex<Inner<P, F>>,
    ready: Condvar,
    plan_cap: usize,
    feedback_cap: usize,
}

impl<P, F> Queue<P, F> {
    /// Queues holding at most `plan_cap` requests and `feedback_cap` feedback; all memory is
    /// taken now.
    pub fn new(plan_cap: usize, feedback_cap: usize) -> Self {
        Queue {
            inner: Mutex::new(Inner {
                plans: VecDeque::with_capacity(plan_cap),
                feedback: VecDeque::with_capacity(feedback_cap),
                closed: false,
            }),
            ready: Condvar::new(),
            plan_cap,
            feedback_cap,
        }
    }

    fn lock(&self) -> MutexGuard<'_, Inner<P, F>> {
        // A panic while holding the lock cannot leave the queues inconsistent (each
        // operation is one push or pop), so a poisoned lock is still usable.
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Queues a request, or gives it back when the queue is full or closed.
    pub fn push_plan(&self, p: P) -> Result<(), P> {
        let mut q = self.lock();
        if q.closed || q.plans.len() == self.plan_cap {
            return Err(p);
        }
        q.plans.push_back(p);
        drop(q);
        self.ready.notify_one();
        Ok(())
    }

    /// Queues feedback, or gives it back when the queue is full or closed.
    pub fn push_feedback(&self, f: F) -> Result<(), F> {
        let mut q = self.lock();
        if q.closed || q.feedback.len() == self.feedback_cap {
            return Err(f);
        }
        q.feedback.push_back(f);
        drop(q);
        self.ready.notify_one();
        Ok(())
    }

    /// Refuses every later push; the taker gets the queued feedback, then the queued
    /// requests as `Job::Refuse`, then `None`.
    pub fn close(&self) {
        self.lock().closed = true;
        self.ready.notify_all();
    }

    /// The next job, waiting while there is none; `None` once closed and empty.
    pub fn next(&self) -> Option<Job<P, F>> {
        let mut q = self.lock();
        loop {
            if let Some(f) = q.feedback.pop_front() {
                return Some(Job::Feedback(f));
            }
            if let Some(p) = q.plans.pop_front() {
                return Some(if q.closed {
                    Job::Refuse(p)
                } else {
                    Job::Plan(p)
                });
            }
            if q.closed {
                return None;
            }
            q = self.ready.wait(q).unwrap_or_else(|e| e.into_inner());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn full_queues_give_items_back_and_feedback_goes_first() {
        let q: Queue<u32, char> = Queue::new(2, 1);
        assert_eq!(q.push_plan(1), Ok(()));
        assert_eq!(q.push_plan(2), Ok(()));
        assert_eq!(q.push_plan(3), Err(3));
        assert_eq!(q.push_feedback('a'), Ok(()));
        assert_eq!(q.push_feedback('b'), Err('b'));
        assert_eq!(q.next(), Some(Job::Feedback('a')));
        assert_eq!(q.next(), Some(Job::Plan(1)));
        assert_eq!(q.push_plan(3), Ok(()));
        assert_eq!(q.next(), Some(Job::Plan(2)));
        q.close();
        assert_eq!(q.push_plan(4), Err(4));
        assert_eq!(q.push_feedback('c'), Err('c'));
        assert_eq!(q.next(), Some(Job::Refuse(3)));
        assert_eq!(q.next(), None);
    }

    #[test]
    fn the_taker_waits_for_work_and_for_close() {
        let q: Arc<Queue<u32, ()>> = Arc::new(Queue::new(4, 4));
        let taker = {
            let q = q.clone();
            std::thread::spawn(move || {
                let mut got = Vec::new();
                while let Some(j) = q.next() {
                    got.push(j);
                }
                got
            })
        };
        for i in 0..3 {
            while q.push_plan(i).is_err() {
                std::thread::yield_now();
            }
        }
        // Wait until the taker has everything, then close.
        while !q.lock().plans.is_empty() {
            std::thread::yield_now();
        }
        q.close();
        let got = taker.join().unwrap();
        assert_eq!(got, [Job::Plan(0), Job::Plan(1), Job::Plan(2)]);
    }
}
