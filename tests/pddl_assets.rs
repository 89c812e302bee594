//! The PDDL engine on the real assets: every PDDLGym, VirtualHome and ALFWorld file parses
//! and grounds, and VirtualHome's gold plans are validated.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nesypr::pddl::{Domain, Failure, GroundTask, Problem, Step};

fn assets() -> PathBuf {
    nesypr::assets::dir()
}

fn files(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e} (run tools/setup)", dir.display()))
        .map(|e| e.expect("directory entry").path())
        .filter(|p| p.extension().is_some_and(|x| x == "pddl"))
        .collect();
    v.sort();
    v
}

fn ground(domain: &Domain, problem: &Path) -> GroundTask {
    let p = Problem::from_file(problem, domain).unwrap_or_else(|e| panic!("{e}"));
    GroundTask::new(domain, &p).unwrap_or_else(|e| panic!("{}: {e}", problem.display()))
}

#[test]
fn pddlgym_domains_and_problems_parse_and_ground() {
    let expected = [
        ("minecraft", 30, 400),
        ("rearrangement", 20, 400),
        ("glibrearrangement", 20, 100),
    ];
    for (name, train, test) in expected {
        let dir = assets().join("pddlgym");
        let d =
            Domain::from_file(&dir.join(format!("{name}.pddl"))).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(d.name, name);
        for (split, count) in [(name.to_string(), train), (format!("{name}_test"), test)] {
            let probs = files(&dir.join(&split));
            assert_eq!(probs.len(), count, "{split}");
            for p in probs {
                let t = ground(&d, &p);
                assert!(!t.operators.is_empty(), "{}: no operator", p.display());
                assert!(!t.goal.is_empty(), "{}: no goal", p.display());
                // Every operator's lists name facts of the task, sorted and distinct.
                for o in &t.operators {
                    for l in [&o.pre.pos, &o.pre.neg, &o.add, &o.del] {
                        assert!(l.windows(2).all(|w| w[0] < w[1]));
                        assert!(l.iter().all(|&f| (f as usize) < t.facts.len()));
                    }
                    assert!(
                        o.pre.is_literal_conjunction(),
                        "PDDLGym is STRIPS with negation"
                    );
                }
            }
        }
    }
}

/// The gold plans of VirtualHome, keyed by problem id (file stem), as bare steps.
fn gold_plans() -> BTreeMap<String, Vec<String>> {
    let text = std::fs::read_to_string(assets().join("virtualhome/gold_pddl_plan.json"))
        .expect("gold_pddl_plan.json (run tools/setup)");
    let v: serde_json::Value = serde_json::from_str(&text).expect("gold plans are JSON");
    v.as_object()
        .expect("a JSON object")
        .iter()
        .map(|(k, steps)| {
            let steps = steps
                .as_array()
                .expect("a list of steps")
                .iter()
                .map(|s| s.as_str().expect("a step string").to_string())
                .collect();
            (k.clone(), steps)
        })
        .collect()
}

#[test]
fn virtualhome_problems_ground_and_gold_plans_validate() {
    let vh = assets().join("virtualhome");
    let d = Domain::from_file(&vh.join("virtualhome.pddl")).unwrap_or_else(|e| panic!("{e}"));
    let gold = gold_plans();
    let mut problems = 0;
    let mut with_gold = 0;
    let mut reached = 0;
    let mut report = vec![];
    for task in std::fs::read_dir(vh.join("problem_pddl")).expect("problem_pddl") {
        for p in files(&task.expect("entry").path()) {
            problems += 1;
            let t = ground(&d, &p);
            let id = p
                .file_stem()
                .and_then(|s| s.to_str())
                .unwrap_or_default()
                .to_string();
            let Some(plan) = gold.get(&id) else { continue };
            with_gold += 1;
            let steps: Vec<Step> = plan
                .iter()
                .enumerate()
                .map(|(i, s)| {
                    let mut st = Step::parse(s).unwrap_or_else(|| panic!("{id}: step `{s}`"));
                    st.line = i + 1;
                    st
                })
                .collect();
            assert!(!t.is_goal(&t.init), "{id}: the goal holds before any step");
            let v = t.validate(&steps, &id);
            if v.valid() {
                reached += 1;
            } else {
                report.push(format!(
                    "{}: {}",
                    p.display(),
                    v.to_string().replace('\n', " | ")
                ));
            }
        }
    }
    assert_eq!(problems, 338);
    // 42 problems have no gold plan in gold_pddl_plan.json.
    assert_eq!(with_gold, 296);
    // Every gold plan is applicable step by step and reaches its goal: none to explain.
    assert_eq!(reached, 296, "gold plans that fail:\n{}", report.join("\n"));
}

#[test]
fn alfworld_domain_parses_and_grounds_with_a_problem() {
    let d =
        Domain::from_file(&assets().join("alfworld/alfred.pddl")).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(d.name, "alfred");
    assert_eq!(d.actions.len(), 15);
    // The type names of `receptacleType`/`objectType` conditions are left to problems.
    let free: Vec<&str> = d.free_names.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(
        free,
        [
            "sinkbasintype",
            "microwavetype",
            "fridgetype",
            "knifetype",
            "butterknifetype"
        ]
    );

    let problem =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/pddl/alfworld_kitchen.pddl");
    let p = Problem::from_file(&problem, &d).unwrap_or_else(|e| panic!("{e}"));
    assert!(p.minimize_cost);
    let t = GroundTask::new(&d, &p).unwrap_or_else(|e| panic!("{e}"));
    let plan = "(gotolocation agent1 loc_start loc_counter countertop1)
        (pickupobject agent1 loc_counter apple1 countertop1)
        (gotolocation agent1 loc_counter loc_fridge fridge1)
        (coolobject agent1 loc_fridge fridge1 apple1)
        (gotolocation agent1 loc_fridge loc_counter countertop1)
        (putobject agent1 loc_counter apple1 countertop1 appletype countertoptype)";
    let steps = nesypr::pddl::parse_plan(plan, "plan").unwrap_or_else(|e| panic!("{e}"));
    let v = t.validate(&steps, "plan");
    assert!(v.valid(), "{v}");
    let cost: u32 = steps
        .iter()
        .map(|s| {
            let r = t.resolve(s, "plan").expect("resolves");
            t.operators[t.operator(r.schema, &r.args).expect("grounded")].cost
        })
        .sum();
    assert_eq!(cost, 1 + 1 + 1 + 5 + 1 + 1);

    // Cooling before holding the apple fails on the precondition that needs it held.
    let bad = nesypr::pddl::parse_plan(
        "(gotolocation agent1 loc_start loc_fridge fridge1)\n(coolobject agent1 loc_fridge fridge1 apple1)",
        "bad",
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let v = t.validate(&bad, "bad");
    let f = v.failure.clone().expect("step 2 fails");
    assert_eq!(
        (f.index, &f.reason),
        (1, &Failure::Precondition("(holds agent1 apple1)".into()))
    );
    assert_eq!(v.goals_met(), 1, "the apple is still on the countertop");
}

/// Breadth-first search, here only to check grounding and simulation against Fast
/// Downward's figures (the planner proper lives in planner/).
fn bfs_plan_length(t: &GroundTask) -> Option<usize> {
    use std::collections::{HashSet, VecDeque};
    let mut seen = HashSet::from([t.init.clone()]);
    let mut queue = VecDeque::from([(t.init.clone(), 0)]);
    while let Some((s, depth)) = queue.pop_front() {
        if t.is_goal(&s) {
            return Some(depth);
        }
        for o in t.applicable(&s) {
            let next = t.operators[o].apply(&s);
            if seen.insert(next.clone()) {
                queue.push_back((next, depth + 1));
            }
        }
    }
    None
}

#[test]
fn minecraft_test_solvability_matches_fast_downward() {
    // MEASUREMENTS.md (Fast Downward 26.6): 11 of the 400 minecraft_test problems are
    // unsolvable and minecraft/problem18 (train) is unsolvable. It also says optimal
    // lengths are 1 to 7, but breadth-first search finds 8 or 9 for nine problems, and 9
    // is optimal by hand for test_problem141: the goal (isplanks new-1) (equipped new-2
    // agent) needs two planks, each crafted from its own log (move, pick, equip,
    // craftplank: 4 steps per log), then (equip new-2): 9.
    let dir = assets().join("pddlgym");
    let d = Domain::from_file(&dir.join("minecraft.pddl")).unwrap_or_else(|e| panic!("{e}"));
    let mut unsolvable = 0;
    let mut lengths = vec![];
    for p in files(&dir.join("minecraft_test")) {
        match bfs_plan_length(&ground(&d, &p)) {
            Some(n) => lengths.push(n),
            None => unsolvable += 1,
        }
    }
    assert_eq!(unsolvable, 11);
    assert_eq!(
        (lengths.iter().min(), lengths.iter().max()),
        (Some(&1), Some(&9))
    );
    assert_eq!(lengths.iter().filter(|&&n| n > 7).count(), 9);
    assert_eq!(
        bfs_plan_length(&ground(&d, &dir.join("minecraft/problem18.pddl"))),
        None
    );
}

#[test]
fn pddlgym_plans_in_both_forms() {
    let dir = assets().join("pddlgym");
    let d = Domain::from_file(&dir.join("minecraft.pddl")).unwrap_or_else(|e| panic!("{e}"));
    let t = ground(&d, &dir.join("minecraft/problem1.pddl"));
    let fd = "(move loc-3-2 loc-1-3)\n(pick grass-0 loc-3-2)\n(equip grass-0 agent)\n(move loc-2-4 loc-3-2)\n; cost = 4 (unit cost)\n";
    let steps = nesypr::pddl::parse_plan(fd, "fd").unwrap_or_else(|e| panic!("{e}"));
    let v = t.validate(&steps, "fd");
    assert!(v.valid(), "{v}");
    let resolved: Vec<_> = steps
        .iter()
        .map(|s| t.resolve(s, "fd").expect("resolves"))
        .collect();
    let paper: Vec<String> = resolved.iter().map(|r| t.paper_form(r)).collect();
    assert_eq!(paper[1], "pick(grass-0:moveable, loc-3-2:static)");
    // The paper's form (with the paper's space before the parenthesis) reads back the same.
    for (r, text) in resolved.iter().zip(&paper) {
        let spaced = text.replacen('(', " (", 1);
        let s = Step::parse(&spaced).expect("paper form parses");
        assert_eq!(&t.resolve(&s, "paper").expect("resolves"), r);
        assert_eq!(
            t.fd_form(r),
            format!(
                "({})",
                s.args.iter().fold(s.action.clone(), |a, b| a + " " + b)
            )
        );
    }
    // Picking where the agent is not: step 1 fails on `(at grass-0 loc-1-3)`.
    let bad =
        nesypr::pddl::parse_plan("pick(grass-0:moveable, loc-1-3:static)", "bad").expect("parses");
    let v = t.validate(&bad, "bad");
    let f = v.failure.expect("fails");
    assert_eq!(
        (f.index, f.line, &f.reason),
        (0, 1, &Failure::Precondition("(at grass-0 loc-1-3)".into()))
    );
    // Moving to a square without its action literal fails on that literal, even though
    // grounding folded it away.
    let bad = nesypr::pddl::parse_plan("(move loc-1-3 loc-1-3)", "bad").expect("parses");
    let v = t.validate(&bad, "bad");
    assert!(
        v.failure.is_none(),
        "move to the square the agent is on is allowed"
    );
    let bad = nesypr::pddl::parse_plan("(move grass-0 loc-1-3)", "bad").expect("parses");
    let f = t
        .validate(&bad, "bad")
        .failure
        .expect("grass-0 is not a location");
    assert_eq!(
        f.reason,
        Failure::Unresolved(
            "bad:1: object `grass-0` is not of type `static` (parameter 1 of `move`)".into()
        )
    );
    // A plan that stops being executable still reports the sub-goals of the state reached.
    let plan = "(move loc-3-2 loc-1-3)\n(fly agent)\n(pick grass-0 loc-3-2)";
    let v = t.validate(&nesypr::pddl::parse_plan(plan, "p").expect("parses"), "p");
    assert_eq!(
        (v.applied, v.failure.as_ref().map(|f| f.index)),
        (1, Some(1))
    );
    assert!(!v.goal_reached && !v.valid());
}
