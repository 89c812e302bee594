//! Eager best-first search: greedy best-first (GBFS), weighted A* and A* are one loop with
//! a different priority, as in Fast Downward's `eager` engine.
//!
//! - Priority: GBFS `h`, weighted A* `g + w·h`, A* `g + h`; ties go to the lower `h`, then
//!   to the state generated first (FIFO), so the same input always gives the same plan.
//! - Preferred operators (GBFS/wA* with h_FF): a second open list holds the states reached
//!   by preferred operators; the two lists alternate, and the preferred one gets 1000
//!   extra turns each time the best `h` so far improves (Fast Downward's boosting).
//! - A* and weighted A* reopen a closed state reached by a cheaper path (needed with
//!   LM-cut, which is admissible but not consistent); GBFS does not.
//! - Every engine searches only the operators the backward relevance analysis keeps
//!   (`relevance`; optimal plans stay optimal) and clears the facts no relevant
//!   operator reads, so that states differing only there are one state.
//! - The goal test is at expansion, so A* with an admissible heuristic returns an
//!   optimal plan. States the heuristic proves dead are pruned; when the open lists run
//!   empty every reachable state has been looked at, which proves the task unsolvable.

use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::fmt;
use std::time::{Duration, Instant};

use super::error::PlannerError;
use super::heuristic::HeuristicKind;
use super::registry::{StateId, StateRegistry};
use super::relevance::Relevance;
use super::successors::Successors;
use crate::pddl::GroundTask;

/// Which priority the open list orders by.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Engine {
    /// Greedy best-first: `h` only, every generated state evaluated.
    Gbfs,
    /// Lazy greedy best-first (Fast Downward's `lazy_greedy`, what `lama-first` runs): a
    /// successor enters the open list with its parent's `h` and is evaluated only when
    /// taken out, so plateaus cost one evaluation per expanded state, not per successor.
    LazyGbfs,
    /// Weighted A*: `g + w·h` (w ≥ 1; 1 is A*).
    WeightedAstar(u32),
    /// A*: `g + h`.
    Astar,
}

impl Engine {
    /// Reads `lazy`, `gbfs`, `astar` or `wastar` (weighted A* with `weight`).
    pub fn parse(name: &str, weight: u32) -> Result<Engine, PlannerError> {
        match name {
            "gbfs" => Ok(Engine::Gbfs),
            "lazy" => Ok(Engine::LazyGbfs),
            "astar" => Ok(Engine::Astar),
            "wastar" if weight == 0 => Err(PlannerError::Weight),
            "wastar" => Ok(Engine::WeightedAstar(weight)),
            _ => Err(PlannerError::UnknownName {
                what: "search engine",
                name: name.into(),
                known: "lazy, gbfs, wastar, astar",
            }),
        }
    }
}

/// What to run and within which limits.
#[derive(Debug, Clone)]
pub struct Config {
    pub engine: Engine,
    pub heuristic: HeuristicKind,
    /// Use the heuristic's preferred operators (only h_FF has them).
    pub preferred: bool,
    /// Wall-clock limit of the search (grounding not included).
    pub timeout: Option<Duration>,
    /// The most states the search may register: its memory bound.
    pub max_states: usize,
    /// Search only the operators the backward relevance analysis keeps (`relevance`);
    /// `false` searches the whole task (what tests compare against).
    pub prune_irrelevant: bool,
}

/// The default memory bound: at 10 million states a registry of these tasks holds well
/// under 2 GiB.
pub const DEFAULT_MAX_STATES: usize = 10_000_000;

impl Config {
    /// The fast satisficing configuration: lazy GBFS, h_FF, preferred operators (Fast
    /// Downward's `lama-first` without its landmark heuristic).
    pub fn satisficing() -> Self {
        Config {
            engine: Engine::LazyGbfs,
            heuristic: HeuristicKind::Ff,
            preferred: true,
            timeout: None,
            max_states: DEFAULT_MAX_STATES,
            prune_irrelevant: true,
        }
    }

    /// The optimal configuration: A* with LM-cut (Fast Downward's `astar(lmcut())`).
    pub fn optimal() -> Self {
        Config {
            engine: Engine::Astar,
            heuristic: HeuristicKind::LmCut,
            preferred: false,
            timeout: None,
            max_states: DEFAULT_MAX_STATES,
            prune_irrelevant: true,
        }
    }
}

/// How a search ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Status {
    Solved,
    /// Every reachable state was looked at (or the relaxation proved the goal
    /// unreachable): no plan exists.
    Unsolvable,
    Timeout,
    /// The registry reached `max_states`.
    MemoryLimit,
}

impl Status {
    /// The process exit code of `nesypr solve`, Fast Downward's where it has one:
    /// 0 solved, 11 proven unsolvable, 22 out of memory (the state bound), 23 out of time.
    pub fn exit_code(self) -> u8 {
        match self {
            Status::Solved => 0,
            Status::Unsolvable => 11,
            Status::MemoryLimit => 22,
            Status::Timeout => 23,
        }
    }
}

impl fmt::Display for Status {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Status::Solved => "solved",
            Status::Unsolvable => "unsolvable (search space exhausted)",
            Status::Timeout => "timeout",
            Status::MemoryLimit => "memory limit (state bound reached)",
        })
    }
}

/// What the search did.
#[derive(Debug, Clone, Default)]
pub struct Stats {
    pub expanded: u64,
    pub generated: u64,
    pub evaluated: u64,
    pub dead_ends: u64,
    pub reopened: u64,
    /// States in the registry at the end.
    pub registered: usize,
    pub registry_bytes: usize,
    /// The heuristic value of the initial state (`None`: a proven dead end).
    pub initial_h: Option<u32>,
    /// Operators left after the relevance analysis.
    pub relevant_operators: usize,
    pub time: Duration,
}

impl fmt::Display for Stats {
    /// `;`-comment lines, so that printed after a plan the output stays a plan file.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let h = self
            .initial_h
            .map_or_else(|| "dead end".to_string(), |h| h.to_string());
        writeln!(
            f,
            "; expanded {} states, generated {}, evaluated {}, dead ends {}, reopened {}",
            self.expanded, self.generated, self.evaluated, self.dead_ends, self.reopened
        )?;
        write!(
            f,
            "; registered {} states ({} KiB), initial h {}, relevant operators {}, search time {:.3} ms",
            self.registered,
            self.registry_bytes.div_ceil(1024),
            h,
            self.relevant_operators,
            self.time.as_secs_f64() * 1e3
        )
    }
}

/// A search's outcome: the plan (operator indices of the task) when solved.
#[derive(Debug, Clone)]
pub struct SearchResult {
    pub status: Status,
    pub plan: Vec<u32>,
    /// Sum of the plan's operator costs.
    pub cost: u64,
    /// Whether the plan is optimal by construction (A* with an admissible heuristic).
    pub optimal: bool,
    pub stats: Stats,
}

/// A registered state's search node.
#[derive(Debug, Clone, Copy)]
struct Node {
    g: u32,
    /// `DEAD` for a proven dead end.
    h: u32,
    parent: StateId,
    op: u32,
    closed: bool,
}

const DEAD: u32 = u32::MAX;
const NONE: u32 = u32::MAX;
/// Extra turns the preferred open list gets when the best `h` improves.
const BOOST: i64 = 1000;

/// An open-list entry: priority, `h`, generation order, state, `g` when pushed.
type Entry = Reverse<(u64, u32, u64, StateId, u32)>;

/// Runs the configured search on `task` from its initial state.
pub fn search(task: &GroundTask, cfg: &Config) -> Result<SearchResult, PlannerError> {
    if cfg.engine == Engine::WeightedAstar(0) {
        return Err(PlannerError::Weight);
    }
    if cfg.engine == Engine::LazyGbfs {
        return Ok(lazy_gbfs(task, cfg));
    }
    let start = Instant::now();
    let deadline = cfg.timeout.map(|t| start + t);
    let rel = relevance(task, cfg);
    let mut heur = cfg.heuristic.build(task, &rel);
    let optimal = cfg.engine == Engine::Astar && heur.admissible();
    let succ = Successors::new(task, &rel);
    let mut reg = StateRegistry::new(task.init.words().len(), cfg.max_states.max(1));
    let mut nodes: Vec<Node> = vec![];
    let mut stats = Stats {
        relevant_operators: rel.count(),
        ..Stats::default()
    };
    let mut open: [BinaryHeap<Entry>; 2] = [BinaryHeap::new(), BinaryHeap::new()];
    let use_pref = cfg.preferred && cfg.engine != Engine::Astar;
    let mut turns = [0i64; 2];
    let mut seq = 0u64;
    let priority = |g: u32, h: u32| -> u64 {
        match cfg.engine {
            Engine::Gbfs | Engine::LazyGbfs => h as u64,
            Engine::WeightedAstar(w) => g as u64 + w as u64 * h as u64,
            Engine::Astar => g as u64 + h as u64,
        }
    };
    let mut preferred = vec![];
    let mut child_pref = vec![];
    let mut ops = vec![];
    let mut init = task.init.clone();
    rel.forget(&mut init);
    let mut state = init.clone();
    let mut child = init.clone();

    let finish = |status, plan, stats, reg: &StateRegistry| {
        Ok(result(task, status, plan, stats, reg, start, optimal))
    };

    let (root, _) = match reg.insert(&init) {
        Ok(x) => x,
        Err(_) => return finish(Status::MemoryLimit, vec![], stats, &reg),
    };
    stats.evaluated += 1;
    let h0 = heur.evaluate(task, &init, &mut preferred);
    stats.initial_h = h0;
    let Some(h0) = h0 else {
        stats.dead_ends += 1;
        return finish(Status::Unsolvable, vec![], stats, &reg);
    };
    nodes.push(Node {
        g: 0,
        h: h0,
        parent: NONE,
        op: NONE,
        closed: false,
    });
    open[0].push(Reverse((priority(0, h0), h0, seq, root, 0)));
    let mut best_h = h0;

    loop {
        if deadline.is_some_and(|d| Instant::now() >= d) {
            return finish(Status::Timeout, vec![], stats, &reg);
        }
        let q = if use_pref && !open[1].is_empty() && (open[0].is_empty() || turns[1] < turns[0]) {
            1
        } else {
            0
        };
        let Some(Reverse((_, _, _, id, g))) = open[q].pop() else {
            return finish(Status::Unsolvable, vec![], stats, &reg);
        };
        turns[q] += 1;
        let node = nodes[id as usize];
        if node.closed || g > node.g {
            continue;
        }
        nodes[id as usize].closed = true;
        reg.load(id, &mut state);
        if task.is_goal(&state) {
            let plan = trace(&nodes, id, |n| (n.parent, n.op));
            return finish(Status::Solved, plan, stats, &reg);
        }
        stats.expanded += 1;
        if use_pref {
            stats.evaluated += 1;
            heur.evaluate(task, &state, &mut preferred);
        }
        succ.applicable(task, &state, &mut ops);
        for &op in &ops {
            let o = &task.operators[op as usize];
            o.apply_into(&state, &mut child);
            rel.forget(&mut child);
            stats.generated += 1;
            let ng = node.g.saturating_add(o.cost);
            let (cid, new) = match reg.insert(&child) {
                Ok(x) => x,
                Err(_) => return finish(Status::MemoryLimit, vec![], stats, &reg),
            };
            let is_pref = use_pref && preferred.binary_search(&op).is_ok();
            let ch;
            if new {
                stats.evaluated += 1;
                let h = heur.evaluate(task, &child, &mut child_pref);
                nodes.push(Node {
                    g: ng,
                    h: h.unwrap_or(DEAD),
                    parent: id,
                    op,
                    closed: h.is_none(),
                });
                let Some(h) = h else {
                    stats.dead_ends += 1;
                    continue;
                };
                if h < best_h {
                    best_h = h;
                    if use_pref {
                        turns[1] -= BOOST;
                    }
                }
                ch = h;
            } else {
                let n = &mut nodes[cid as usize];
                if n.h == DEAD || ng >= n.g || cfg.engine == Engine::Gbfs {
                    continue;
                }
                if n.closed {
                    stats.reopened += 1;
                    n.closed = false;
                }
                n.g = ng;
                n.parent = id;
                n.op = op;
                ch = n.h;
            }
            seq += 1;
            let e = Reverse((priority(ng, ch), ch, seq, cid, ng));
            if is_pref {
                open[1].push(e);
            }
            open[0].push(e);
        }
    }
}

/// The relevance analysis `cfg` asks for.
fn relevance(task: &GroundTask, cfg: &Config) -> Relevance {
    if cfg.prune_irrelevant {
        Relevance::new(task)
    } else {
        Relevance::everything(task)
    }
}

/// The operators from the root to `id`, following `link` (parent, operator).
fn trace<N>(nodes: &[N], id: StateId, link: impl Fn(&N) -> (StateId, u32)) -> Vec<u32> {
    let mut plan = vec![];
    let mut at = id;
    loop {
        let (parent, op) = link(&nodes[at as usize]);
        if parent == NONE {
            break;
        }
        plan.push(op);
        at = parent;
    }
    plan.reverse();
    plan
}

fn result(
    task: &GroundTask,
    status: Status,
    plan: Vec<u32>,
    mut stats: Stats,
    reg: &StateRegistry,
    start: Instant,
    optimal: bool,
) -> SearchResult {
    stats.registered = reg.len();
    stats.registry_bytes = reg.bytes();
    stats.time = start.elapsed();
    let cost = plan
        .iter()
        .map(|&o| task.operators[o as usize].cost as u64)
        .sum();
    SearchResult {
        status,
        plan,
        cost,
        optimal: optimal && status == Status::Solved,
        stats,
    }
}

/// A lazy open-list entry: parent's `h`, order, parent state (`NONE`: the root), operator.
type LazyEntry = Reverse<(u32, u64, StateId, u32)>;

/// Lazy GBFS with preferred operators and boosting, Fast Downward's `lazy_greedy`: no
/// reopening, each state evaluated once when it is first taken out of an open list.
fn lazy_gbfs(task: &GroundTask, cfg: &Config) -> SearchResult {
    let start = Instant::now();
    let deadline = cfg.timeout.map(|t| start + t);
    let rel = relevance(task, cfg);
    let mut heur = cfg.heuristic.build(task, &rel);
    let succ = Successors::new(task, &rel);
    let mut reg = StateRegistry::new(task.init.words().len(), cfg.max_states.max(1));
    // Per registered state: (parent, operator, g); every registered state is closed.
    let mut nodes: Vec<(StateId, u32, u32)> = vec![];
    let mut stats = Stats {
        relevant_operators: rel.count(),
        ..Stats::default()
    };
    let mut open: [BinaryHeap<LazyEntry>; 2] = [BinaryHeap::new(), BinaryHeap::new()];
    let use_pref = cfg.preferred;
    let mut turns = [0i64; 2];
    let mut seq = 0u64;
    let mut best_h = u32::MAX;
    let mut preferred = vec![];
    let mut ops = vec![];
    let mut parent = task.init.clone();
    let mut state = task.init.clone();
    open[0].push(Reverse((0, 0, NONE, NONE)));
    let done = |status, plan, stats, reg: &StateRegistry| {
        result(task, status, plan, stats, reg, start, false)
    };
    loop {
        if deadline.is_some_and(|d| Instant::now() >= d) {
            return done(Status::Timeout, vec![], stats, &reg);
        }
        let q = if use_pref && !open[1].is_empty() && (open[0].is_empty() || turns[1] < turns[0]) {
            1
        } else {
            0
        };
        let Some(Reverse((_, _, pid, op))) = open[q].pop() else {
            return done(Status::Unsolvable, vec![], stats, &reg);
        };
        turns[q] += 1;
        let g = if pid == NONE {
            state.copy_from(&task.init);
            0
        } else {
            reg.load(pid, &mut parent);
            let o = &task.operators[op as usize];
            o.apply_into(&parent, &mut state);
            stats.generated += 1;
            nodes[pid as usize].2.saturating_add(o.cost)
        };
        rel.forget(&mut state);
        let id = match reg.insert(&state) {
            Ok((_, false)) => continue,
            Ok((id, true)) => id,
            Err(_) => return done(Status::MemoryLimit, vec![], stats, &reg),
        };
        nodes.push((pid, op, g));
        stats.evaluated += 1;
        let h = heur.evaluate(task, &state, &mut preferred);
        if pid == NONE {
            stats.initial_h = h;
        }
        let Some(h) = h else {
            stats.dead_ends += 1;
            continue;
        };
        if task.is_goal(&state) {
            let plan = trace(&nodes, id, |n| (n.0, n.1));
            return done(Status::Solved, plan, stats, &reg);
        }
        if h < best_h {
            if use_pref && best_h != u32::MAX {
                turns[1] -= BOOST;
            }
            best_h = h;
        }
        stats.expanded += 1;
        succ.applicable(task, &state, &mut ops);
        for &o in &ops {
            seq += 1;
            let e = Reverse((h, seq, id, o));
            if use_pref && preferred.binary_search(&o).is_ok() {
                open[1].push(e);
            }
            open[0].push(e);
        }
    }
}
