//! Evaluation suites: which problems make up each task set, and the seeded orders the
//! continual streams run them in (paper §5.1, App. B).
//!
//! - PDDLGym (open loop): the test split without its unsolvable problems (minecraft 389
//!   of 400, as the paper), and the train split; order `s` is a Fisher-Yates shuffle
//!   seeded with `s` (the paper's 9 task sequences are seeds 0-8).
//! - VirtualHome (closed loop): the fixed train / seen / unseen split of
//!   `eval/splits/virtualhome.json` (77 / 112 / 52 as App. B; rule in [`VhSplit::derive`]),
//!   and two groupings of its 26 task types into 4 sets each, following CL-ALFRED: by
//!   behaviour (the paper's task kinds: switch devices, hold, sit/lie/be next to, place
//!   objects) and by environment (the room the task happens in). Order `s` runs the 4
//!   groups in the rotation `s mod 4` (each group once in each position over 4 orders),
//!   the tasks of each group shuffled with seed `s`.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::EvalError;
use super::optimal::Optimal;
use crate::memory::weights::Rng;
use crate::train::{TrainConfig, problem_files};

/// How the agent meets a task.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Loop {
    /// A whole plan from the initial observation; only success or failure comes back.
    Open,
    /// One action per step from the current observation, within a step budget.
    Closed,
}

/// Which VirtualHome grouping a closed-loop suite runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Grouping {
    Behavior,
    Environment,
}

/// One evaluation suite.
#[derive(Debug, Clone, Copy)]
pub struct Suite {
    pub name: &'static str,
    /// The domain file, relative to the asset folder.
    pub domain: &'static str,
    pub mode: Loop,
    /// The bundle evaluated unless `--bundle` says otherwise.
    pub bundle: &'static str,
    /// The paper's number of orders.
    pub orders: usize,
    /// The task sets, in the order the tables show them.
    pub sets: &'static [&'static str],
    grouping: Option<Grouping>,
}

/// Every suite `nesypr eval --suite` knows.
pub const SUITES: [Suite; 5] = [
    pddlgym("minecraft", "pddlgym/minecraft.pddl"),
    pddlgym("rearrangement", "pddlgym/rearrangement.pddl"),
    pddlgym("glibrearrangement", "pddlgym/glibrearrangement.pddl"),
    virtualhome("virtualhome-behavior", Grouping::Behavior),
    virtualhome("virtualhome-environment", Grouping::Environment),
];

const fn pddlgym(name: &'static str, domain: &'static str) -> Suite {
    Suite {
        name,
        domain,
        mode: Loop::Open,
        bundle: name,
        orders: 9,
        sets: &["train", "test"],
        grouping: None,
    }
}

const fn virtualhome(name: &'static str, grouping: Grouping) -> Suite {
    Suite {
        name,
        domain: VH_DOMAIN,
        mode: Loop::Closed,
        bundle: "virtualhome",
        orders: 4,
        sets: &["train", "seen", "unseen"],
        grouping: Some(grouping),
    }
}

/// The open-loop task set of the planner comparison's hardest problems: the
/// `HARDEST_TASKS` test problems with the longest optimal plans (not in the default sets).
pub const HARDEST: &str = "hardest";
pub const HARDEST_TASKS: usize = 20;

/// VirtualHome's domain file and problem folder, relative to the asset folder.
pub const VH_DOMAIN: &str = "virtualhome/virtualhome.pddl";
pub const VH_PROBLEMS: &str = "virtualhome/problem_pddl";

/// The PDDLGym problem folders of a suite: (train, test), relative to the asset folder.
pub fn pddlgym_folders(name: &str) -> (String, String) {
    (format!("pddlgym/{name}"), format!("pddlgym/{name}_test"))
}

impl Suite {
    pub fn find(name: &str) -> Result<&'static Suite, EvalError> {
        SUITES
            .iter()
            .find(|s| s.name == name)
            .ok_or_else(|| EvalError::Unknown {
                what: "suite",
                name: name.into(),
                known: SUITES.map(|s| s.name).join(", "),
            })
    }

    /// The solvable tasks of `set` (asset-relative paths, name order).
    pub fn tasks(
        &self,
        set: &str,
        optimal: &Optimal,
        split: &VhSplit,
    ) -> Result<Vec<String>, EvalError> {
        let hardest = set == HARDEST && self.mode == Loop::Open;
        if !self.sets.contains(&set) && !hardest {
            let extra = if self.mode == Loop::Open {
                format!(", {HARDEST}")
            } else {
                String::new()
            };
            return Err(EvalError::Unknown {
                what: "task set",
                name: set.into(),
                known: self.sets.join(", ") + &extra,
            });
        }
        if hardest {
            let mut test = self.tasks("test", optimal, split)?;
            // Longest optimal plan first; name order among equals (a stable sort).
            test.sort_by_key(|t| std::cmp::Reverse(optimal.length(t).ok().flatten()));
            test.truncate(HARDEST_TASKS);
            return Ok(test);
        }
        if self.grouping.is_some() {
            return Ok(match set {
                "train" => split.train.clone(),
                "seen" => split.seen.clone(),
                _ => split.unseen.clone(),
            });
        }
        let (train, test) = pddlgym_folders(self.name);
        let folder = if set == "train" { train } else { test };
        let mut out = Vec::new();
        for path in asset_paths(&folder)? {
            if optimal.length(&path)?.is_some() {
                out.push(path);
            }
        }
        Ok(out)
    }

    /// The tasks of a set in the order of seed `seed`.
    pub fn order(
        &self,
        tasks: &[String],
        seed: u64,
        split: &VhSplit,
    ) -> Result<Vec<String>, EvalError> {
        let mut rng = Rng::new(seed);
        let Some(g) = self.grouping else {
            let mut v = tasks.to_vec();
            shuffle(&mut v, &mut rng);
            return Ok(v);
        };
        let groups = split.groups(g);
        let mut by_group: Vec<Vec<String>> = vec![Vec::new(); groups.len()];
        for t in tasks {
            let ty = task_type(t);
            let gi = groups
                .iter()
                .position(|(_, types)| types.iter().any(|x| x == ty))
                .ok_or_else(|| EvalError::Split(format!("task type {ty} is in no group")))?;
            by_group[gi].push(t.clone());
        }
        let n = groups.len();
        let mut out = Vec::with_capacity(tasks.len());
        for k in 0..n {
            let gi = (k + seed as usize) % n;
            let mut v = std::mem::take(&mut by_group[gi]);
            shuffle(&mut v, &mut rng);
            out.extend(v);
        }
        Ok(out)
    }
}

/// The `.pddl` files of a folder as asset-relative paths, in `problem_files`' order.
pub fn asset_paths(folder: &str) -> Result<Vec<String>, EvalError> {
    Ok(problem_files(folder, &[])?
        .iter()
        .filter_map(|p| {
            p.file_name()
                .map(|n| format!("{folder}/{}", n.to_string_lossy()))
        })
        .collect())
}

/// The task type of a VirtualHome problem path: its folder's name.
pub fn task_type(path: &str) -> &str {
    Path::new(path)
        .parent()
        .and_then(|p| p.file_name())
        .and_then(|n| n.to_str())
        .unwrap_or("")
}

fn shuffle<T>(v: &mut [T], rng: &mut Rng) {
    for i in (1..v.len()).rev() {
        v.swap(i, rng.below(i + 1));
    }
}

/// Task types held out as unseen: entirely new tasks, at least one in every behaviour and
/// environment group, 52 solvable non-trivial problems in all.
const UNSEEN: [&str; 6] = [
    "Listen_to_music",
    "Browse_internet",
    "Wash_teeth",
    "Go_to_toilet",
    "Wash_dishes_with_dishwasher",
    "Make_coffee",
];

/// Behaviour groups: the paper's task kinds (App. B, "Examples of tasks").
const BEHAVIOR: [(&str, &[&str]); 4] = [
    (
        "switch devices on",
        &[
            "Turn_on_light",
            "Watch_TV",
            "Change_TV_channel",
            "Listen_to_music",
            "Work",
            "Write_an_email",
            "Browse_internet",
        ],
    ),
    (
        "hold objects",
        &[
            "Pick_up_phone",
            "Drink",
            "Read_book",
            "Brush_teeth",
            "Wash_teeth",
        ],
    ),
    (
        "sit, lie, be next to",
        &[
            "Relax_on_sofa",
            "Go_to_sleep",
            "Go_to_toilet",
            "Pet_cat",
            "Take_shower",
            "Get_some_water",
            "Wash_hands",
        ],
    ),
    (
        "place objects",
        &[
            "Put_groceries_in_Fridge",
            "Set_up_table",
            "Cook_some_food",
            "Make_coffee",
            "Wash_clothes",
            "Wash_dishes_by_hand",
            "Wash_dishes_with_dishwasher",
        ],
    ),
];

/// Environment groups: the room the task happens in (CL-ALFRED's four scene kinds).
const ENVIRONMENT: [(&str, &[&str]); 4] = [
    (
        "kitchen",
        &[
            "Cook_some_food",
            "Make_coffee",
            "Put_groceries_in_Fridge",
            "Wash_dishes_by_hand",
            "Wash_dishes_with_dishwasher",
            "Drink",
            "Get_some_water",
            "Set_up_table",
        ],
    ),
    (
        "living room",
        &[
            "Watch_TV",
            "Change_TV_channel",
            "Relax_on_sofa",
            "Pet_cat",
            "Listen_to_music",
            "Turn_on_light",
        ],
    ),
    (
        "bedroom and office",
        &[
            "Go_to_sleep",
            "Read_book",
            "Work",
            "Write_an_email",
            "Browse_internet",
            "Pick_up_phone",
        ],
    ),
    (
        "bathroom",
        &[
            "Brush_teeth",
            "Wash_teeth",
            "Wash_hands",
            "Take_shower",
            "Go_to_toilet",
            "Wash_clothes",
        ],
    ),
];

/// The paper's set sizes (App. B).
const TRAIN: usize = 77;
const SEEN: usize = 112;

/// The fixed VirtualHome split and groupings, as committed in `eval/splits/virtualhome.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct VhSplit {
    pub rule: String,
    pub unseen_types: Vec<String>,
    pub behavior_groups: Vec<(String, Vec<String>)>,
    pub environment_groups: Vec<(String, Vec<String>)>,
    pub train: Vec<String>,
    pub seen: Vec<String>,
    pub unseen: Vec<String>,
    /// Solvable problems of seen task types in no set (the paper uses 241 of 338).
    pub left_out: Vec<String>,
    pub unsolvable: Vec<String>,
    /// Problems whose goal holds in the initial state (an empty goal): no task at all.
    pub trivial: Vec<String>,
}

/// Where the split is committed, relative to the repository root.
pub const SPLIT_FILE: &str = "eval/splits/virtualhome.json";

impl VhSplit {
    /// The split from every VirtualHome problem (asset-relative path, optimal length;
    /// `None`: unsolvable, 0: trivial, both left out): the unseen task types' problems are
    /// the unseen set; the other types' problems are shuffled per type (seed 0), 189 of
    /// them are apportioned to the types by largest remainder, and each type's share is cut
    /// into train then seen, again by largest remainder (77 train, 112 seen in all); the
    /// rest is left out.
    pub fn derive(problems: &[(String, Option<usize>)]) -> VhSplit {
        let mut by_type: BTreeMap<&str, Vec<String>> = BTreeMap::new();
        let mut s = VhSplit {
            rule: "VhSplit::derive (src/eval/suite.rs): unsolvable and trivial (empty goal) \
                   problems left out; unseen = all other problems of unseen_types; per other \
                   type, problems shuffled (seed 0), 189 apportioned over types by largest \
                   remainder, each type's share cut into train (77 in all) then seen (112)"
                .into(),
            unseen_types: UNSEEN.map(String::from).to_vec(),
            behavior_groups: groups(&BEHAVIOR),
            environment_groups: groups(&ENVIRONMENT),
            ..VhSplit::default()
        };
        for (path, optimal) in problems {
            let ty = task_type(path);
            if optimal.is_none() {
                s.unsolvable.push(path.clone());
            } else if *optimal == Some(0) {
                s.trivial.push(path.clone());
            } else if UNSEEN.contains(&ty) {
                s.unseen.push(path.clone());
            } else {
                by_type.entry(ty).or_default().push(path.clone());
            }
        }
        let mut rng = Rng::new(0);
        let types: Vec<Vec<String>> = by_type
            .into_values()
            .map(|mut v| {
                shuffle(&mut v, &mut rng);
                v
            })
            .collect();
        let used = apportion(
            &types.iter().map(Vec::len).collect::<Vec<_>>(),
            TRAIN + SEEN,
        );
        let train = apportion(&used, TRAIN);
        for ((v, &u), &t) in types.iter().zip(&used).zip(&train) {
            s.train.extend_from_slice(&v[..t]);
            s.seen.extend_from_slice(&v[t..u]);
            s.left_out.extend_from_slice(&v[u..]);
        }
        s
    }

    /// Reads the committed split.
    pub fn read(path: &Path) -> Result<VhSplit, EvalError> {
        let text = std::fs::read_to_string(path).map_err(|source| EvalError::Io {
            path: path.into(),
            source,
        })?;
        serde_json::from_str(&text).map_err(|e| EvalError::Json {
            path: path.into(),
            msg: e.to_string(),
        })
    }

    /// This split with the train / seen / unseen lists of a VirtualHome training config (a
    /// bundle must be evaluated on the split it was trained on): train = the domain's
    /// `problems`, seen and unseen = its named `splits`. Unsolvable and trivial problems
    /// stay out of every set, as in [`VhSplit::derive`]; the groupings are kept.
    pub fn adopt(&self, config: &TrainConfig, source: &str) -> Result<VhSplit, EvalError> {
        let d = config
            .domains
            .iter()
            .find(|d| d.domain == VH_DOMAIN)
            .ok_or_else(|| EvalError::Split(format!("{source} trains no {VH_DOMAIN}")))?;
        let skip: BTreeSet<&String> = self.unsolvable.iter().chain(&self.trivial).collect();
        let list = |folder: &str, names: &[String]| -> Vec<String> {
            names
                .iter()
                .map(|n| format!("{folder}/{n}"))
                .filter(|p| !skip.contains(p))
                .collect()
        };
        let named = |name: &str| {
            d.splits
                .get(name)
                .map(|v| list(&d.test, v))
                .ok_or_else(|| EvalError::Split(format!("{source} has no split `{name}`")))
        };
        let mut s = VhSplit {
            rule: format!(
                "the lists of {source} (train: problems; seen, unseen: splits), unsolvable and \
                 trivial (empty goal) problems left out"
            ),
            train: list(&d.train, &d.problems),
            seen: named("seen")?,
            unseen: named("unseen")?,
            ..self.clone()
        };
        let types: BTreeSet<&str> = s.unseen.iter().map(|p| task_type(p)).collect();
        s.unseen_types = types.into_iter().map(String::from).collect();
        let used: BTreeSet<&String> = s.train.iter().chain(&s.seen).chain(&s.unseen).collect();
        let all = self.train.iter().chain(&self.seen).chain(&self.unseen);
        s.left_out = all
            .chain(&self.left_out)
            .filter(|p| !used.contains(p))
            .cloned()
            .collect();
        s.left_out.sort();
        Ok(s)
    }

    pub fn groups(&self, g: Grouping) -> &[(String, Vec<String>)] {
        match g {
            Grouping::Behavior => &self.behavior_groups,
            Grouping::Environment => &self.environment_groups,
        }
    }
}

fn groups(g: &[(&str, &[&str])]) -> Vec<(String, Vec<String>)> {
    g.iter()
        .map(|(n, ts)| (n.to_string(), ts.iter().map(|t| t.to_string()).collect()))
        .collect()
}

/// Largest-remainder apportionment of `total` over `sizes` (each share at most its size,
/// `total` at most the sum); ties go to the earlier entry.
fn apportion(sizes: &[usize], total: usize) -> Vec<usize> {
    let sum: usize = sizes.iter().sum();
    if sum == 0 {
        return vec![0; sizes.len()];
    }
    let total = total.min(sum);
    let mut share: Vec<usize> = sizes.iter().map(|&n| n * total / sum).collect();
    let mut order: Vec<usize> = (0..sizes.len()).collect();
    // Remainders n·total mod sum, largest first.
    order.sort_by_key(|&i| std::cmp::Reverse(sizes[i] * total % sum));
    let mut left = total - share.iter().sum::<usize>();
    for &i in order.iter().cycle().take(sizes.len() * 2) {
        if left == 0 {
            break;
        }
        if share[i] < sizes[i] {
            share[i] += 1;
            left -= 1;
        }
    }
    share
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn apportion_hits_the_total_within_sizes() {
        assert_eq!(apportion(&[1, 2, 3], 3), vec![1, 1, 1]);
        assert_eq!(apportion(&[10, 10], 5), vec![3, 2]);
        assert_eq!(apportion(&[1, 1, 1], 2), vec![1, 1, 0]);
        assert_eq!(apportion(&[0, 4], 9), vec![0, 4]);
        let sizes = [
            1, 2, 2, 3, 3, 4, 6, 7, 5, 13, 19, 22, 22, 23, 23, 26, 31, 31, 35,
        ];
        let used = apportion(&sizes, 189);
        assert_eq!(used.iter().sum::<usize>(), 189);
        assert!(used.iter().zip(&sizes).all(|(u, n)| u <= n));
        assert_eq!(apportion(&used, 77).iter().sum::<usize>(), 77);
    }

    #[test]
    fn groupings_cover_every_type_once() {
        for g in [&BEHAVIOR, &ENVIRONMENT] {
            let mut all: Vec<&str> = g.iter().flat_map(|(_, t)| t.iter().copied()).collect();
            all.sort();
            let n = all.len();
            all.dedup();
            assert_eq!((n, all.len()), (26, 26));
            for u in UNSEEN {
                assert!(all.contains(&u));
            }
            // Every group has an unseen type, so every unseen stream sees all 4 groups.
            for (name, types) in g.iter() {
                assert!(types.iter().any(|t| UNSEEN.contains(t)), "{name}");
            }
        }
    }

    #[test]
    fn orders_are_seeded_permutations() {
        let s = Suite::find("minecraft").unwrap();
        let tasks: Vec<String> = (0..20).map(|i| format!("t{i}")).collect();
        let split = VhSplit::default();
        let a = s.order(&tasks, 3, &split).unwrap();
        assert_eq!(a, s.order(&tasks, 3, &split).unwrap());
        assert_ne!(a, s.order(&tasks, 4, &split).unwrap());
        let mut sorted = a.clone();
        sorted.sort_by_key(|t| t[1..].parse::<u32>().unwrap());
        assert_eq!(sorted, tasks);
        assert!(Suite::find("blocks").is_err());
    }

    #[test]
    fn virtualhome_orders_rotate_the_groups() {
        let problems: Vec<(String, Option<usize>)> = BEHAVIOR
            .iter()
            .flat_map(|(_, ts)| ts.iter())
            .flat_map(|t| (0..6).map(move |i| (format!("vh/{t}/{i}_1.pddl"), Some(3))))
            .collect();
        let split = VhSplit::derive(&problems);
        let suite = Suite::find("virtualhome-behavior").unwrap();
        let group_of = |t: &str| {
            BEHAVIOR
                .iter()
                .position(|(_, ts)| ts.contains(&task_type(t)))
                .unwrap()
        };
        for seed in 0..4u64 {
            let o = suite.order(&split.unseen, seed, &split).unwrap();
            assert_eq!(o.len(), split.unseen.len());
            let mut seq: Vec<usize> = o.iter().map(|t| group_of(t)).collect();
            seq.dedup();
            let want: Vec<usize> = (0..4).map(|k| (k + seed as usize) % 4).collect();
            assert_eq!(seq, want, "seed {seed}: groups run once each, rotated");
        }
    }
}
