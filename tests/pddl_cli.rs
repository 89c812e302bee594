//! `nesypr validate DOMAIN PROBLEM PLAN`: exit 0 only for a valid plan reaching the goal.

use std::process::Command;

fn validate(plan: &str) -> (i32, String, String) {
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("plan.txt");
    std::fs::write(&path, plan).expect("write plan");
    let a = nesypr::assets::dir().join("pddlgym");
    let out = Command::new(env!("CARGO_BIN_EXE_nesypr"))
        .arg("validate")
        .arg(a.join("minecraft.pddl"))
        .arg(a.join("minecraft/problem1.pddl"))
        .arg(&path)
        .output()
        .expect("run nesypr");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn valid_plan_exits_zero() {
    let (code, out, _) = validate(
        "(move loc-3-2 loc-1-3)\npick(grass-0:moveable, loc-3-2:static)\nequip grass-0 agent\n(move loc-2-4 loc-3-2)\n",
    );
    assert_eq!(code, 0, "{out}");
    assert!(
        out.contains("goal reached (2 of 2 sub-goals hold)"),
        "{out}"
    );
}

#[test]
fn plan_short_of_the_goal_exits_one() {
    let (code, out, _) =
        validate("(move loc-3-2 loc-1-3)\n(pick grass-0 loc-3-2)\n(equip grass-0 agent)\n");
    assert_eq!(code, 1);
    assert!(
        out.contains("all 3 steps applicable") && out.contains("1 of 2 sub-goals"),
        "{out}"
    );
}

#[test]
fn inapplicable_step_and_bad_plan_exit_one() {
    let (code, out, _) = validate("(equip grass-0 agent)\n");
    assert_eq!(code, 1);
    assert!(
        out.contains("step 1 (line 1) (equip grass-0 agent) is not applicable: (inventory grass-0) does not hold"),
        "{out}"
    );
    let (code, out, _) = validate("(fly loc-0-0)\n");
    assert_eq!(code, 1);
    assert!(
        out.contains("step 1 (line 1) (fly loc-0-0) cannot be executed: ")
            && out.contains("plan.txt:1: unknown action `fly`"),
        "{out}"
    );
    let (code, _, err) = validate("(move (loc-0-0)\n");
    assert_eq!(code, 1);
    assert!(
        err.contains("plan.txt:1: cannot read `(move (loc-0-0)` as an action"),
        "{err}"
    );
}
