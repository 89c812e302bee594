//! Fuzzes the plan reader and validator: the input is a plan, optionally followed by a NUL
//! byte, a domain, a NUL byte and a problem. Any plan text must give steps or an error,
//! never a panic; on a small task that grounds, the steps are validated, and every step that
//! resolves prints (in the FD and in the paper's form) to text that reads back as itself.
#![no_main]

use libfuzzer_sys::fuzz_target;
#[allow(dead_code, unused_imports)]
#[path = "../../src/pddl/mod.rs"]
mod pddl;

use pddl::{Domain, GroundTask, Problem, Step, parse_plan};

fuzz_target!(|data: &[u8]| {
    let text = String::from_utf8_lossy(data);
    let mut parts = text.splitn(3, '\0');
    let plan = parts.next().unwrap_or("");
    let (dom, prob) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""));
    let Ok(steps) = parse_plan(plan, "fuzz-plan") else {
        return;
    };
    let Ok(d) = Domain::parse(dom, "fuzz-domain") else {
        return;
    };
    let Ok(p) = Problem::parse(prob, "fuzz-problem", &d) else {
        return;
    };
    let small = d.constants.len() + p.objects.len() <= 40
        && d.actions.iter().all(|a| a.params.len() <= 4)
        && dom.matches("forall").count() + dom.matches("exists").count() <= 3;
    if !small {
        return;
    }
    let Ok(t) = GroundTask::new(&d, &p) else {
        return;
    };
    let _ = t.validate(&steps, "fuzz-plan");
    for s in &steps {
        let Ok(r) = t.resolve(s, "fuzz-plan") else {
            continue;
        };
        for form in [t.fd_form(&r), t.paper_form(&r)] {
            let back = Step::parse(&form).expect("a printed step reads back");
            assert_eq!((&back.action, &back.args), (&s.action, &s.args), "{form}");
        }
    }
});
