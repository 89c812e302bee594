//! The training data path on the real PDDLGym minecraft assets: the teacher labels every
//! train problem but the unsolvable problem18, its plans pass the validator in the
//! compact syntax, renamed views stay valid, and prompts carry no action literals.

use nesypr::assets;
use nesypr::memory::weights::Rng;
use nesypr::pddl::{Domain, GroundTask, Problem, parse_plan};
use nesypr::prompt::{self, View};
use nesypr::train::{label, problem_files};

#[test]
fn minecraft_train_split_is_labelled_and_prompted() {
    let d = Domain::from_file(&assets::dir().join("pddlgym/minecraft.pddl")).unwrap();
    let files = problem_files("pddlgym/minecraft", &[]).unwrap();
    assert_eq!(files.len(), 30);
    let knowledge = prompt::domain_part(&d);
    assert!(!knowledge.contains("(move ?var0)"), "{knowledge}");
    let mut rng = Rng::new(1);
    let mut unsolved = Vec::new();
    for f in &files {
        let p = Problem::from_file(f, &d).unwrap();
        let task = GroundTask::new(&d, &p).unwrap();
        let Some(label) = label::label(&task, 200_000) else {
            unsolved.push(f.file_name().unwrap().to_string_lossy().to_string());
            continue;
        };
        assert!(label.optimal, "{}", f.display());
        let plan = label.ops;
        for view in [View::default(), prompt::random_view(&d, &p, &mut rng)] {
            let text = prompt::plan_part(&task, &plan, &view);
            let task_text = prompt::task_part(&d, &p, &view);
            assert!(!task_text.contains("(craftplank "), "{task_text}");
            // Read back in the problem's names, the plan is valid.
            let back = prompt::inverse(&view).apply(&text);
            let body = back.trim_end_matches(prompt::END);
            let steps = parse_plan(body, "plan").unwrap();
            assert!(task.validate(&steps, "plan").valid(), "{body}");
        }
    }
    assert_eq!(unsolved, ["problem18.pddl"]);
}
