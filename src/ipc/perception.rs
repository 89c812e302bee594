//! `nesypr client`: a stand-in for the robot's perception and executor processes. It reads
//! PDDL problem files, sends each as a plan request (the problem's objects, initial facts as
//! the observation, and goal), prints the plans, and with `feedback` runs each plan in the
//! PDDL simulator on its problem (the executor's part) and reports success or failure to the
//! daemon, printing the acknowledgement.

use std::io::Write;
use std::path::PathBuf;
use std::time::Duration;

use crate::pddl::{Domain, GroundTask, Problem, parse_plan};

use super::client::{Client, Task};
use super::{IpcError, Status};

/// What to send.
#[derive(Debug, Clone)]
pub struct Options {
    pub instance: String,
    /// The domain file the problems are parsed against (the request carries its name).
    pub domain: PathBuf,
    pub problems: Vec<PathBuf>,
    /// Simulate each plan and send the verdict as feedback.
    pub feedback: bool,
    /// Longest wait for one answer.
    pub timeout: Duration,
}

/// Counts over the problems sent.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counts {
    pub sent: usize,
    pub planned: usize,
    /// Plans that the simulator ran to the goal (only counted with `feedback`).
    pub succeeded: usize,
    pub acknowledged: usize,
}

/// Sends every problem in turn, writing one report per problem to `out`.
pub fn run(opts: &Options, out: &mut dyn Write) -> Result<Counts, IpcError> {
    let domain = Domain::from_file(&opts.domain)?;
    let mut client = Client::connect(&opts.instance)?;
    let mut n = Counts::default();
    let w = |e: std::io::Error| IpcError::Io {
        path: "standard output".into(),
        source: e,
    };
    for path in &opts.problems {
        let problem = Problem::from_file(path, &domain)?;
        let id = client.new_task_id();
        let r = client.plan(id, &Task::of(&problem), opts.timeout)?;
        n.sent += 1;
        writeln!(
            out,
            "{}: {:?}, task {id:#x}, {} actions, {} + {} tokens, round trip {:.1} ms (daemon {:.1} ms: queued {:.1}, prefill {:.1}, reconstruct {:.1}, decode {:.1})",
            path.display(),
            r.status,
            r.actions,
            r.tokens_in,
            r.tokens_out,
            ms(r.round_trip),
            ms(r.handled),
            ms(r.queued),
            ms(r.prefill),
            ms(r.reconstruct),
            ms(r.decode)
        )
        .map_err(w)?;
        if r.status != Status::Planned {
            writeln!(out, "  {}", r.text).map_err(w)?;
            continue;
        }
        n.planned += 1;
        for a in r.plan() {
            writeln!(out, "  {a}").map_err(w)?;
        }
        if opts.feedback {
            let task = GroundTask::new(&domain, &problem)?;
            let file = format!("plan of task {id:#x}");
            let success = match parse_plan(&r.text, &file) {
                Ok(steps) => task.validate(&steps, &file).valid(),
                Err(_) => false,
            };
            n.succeeded += success as usize;
            let ack = client.feedback(id, success, opts.timeout)?;
            n.acknowledged += 1;
            writeln!(
                out,
                "  executed: {}; feedback {:?}",
                if success { "success" } else { "failure" },
                ack.status
            )
            .map_err(w)?;
        }
    }
    Ok(n)
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}
