//! Fuzzes the PDDL parser: the input is a domain, optionally followed by a NUL byte and
//! a problem. Any input must give a value or an error, never a panic; small tasks that
//! parse are grounded and simulated too.
#![no_main]

use libfuzzer_sys::fuzz_target;
#[allow(dead_code, unused_imports)]
#[path = "../../src/pddl/mod.rs"]
mod pddl;

use pddl::{Domain, GroundTask, Problem};

fuzz_target!(|data: &[u8]| {
    let text = String::from_utf8_lossy(data);
    let (dom, prob) = text.split_once('\0').unwrap_or((&text, ""));
    let Ok(d) = Domain::parse(dom, "fuzz-domain") else {
        return;
    };
    // Printing must give text that parses again.
    let again = Domain::parse(&d.to_string(), "printed").expect("printed domain parses");
    assert_eq!(again.actions, d.actions);
    let Ok(p) = Problem::parse(prob, "fuzz-problem", &d) else {
        return;
    };
    let small = d.constants.len() + p.objects.len() <= 6
        && d.actions.iter().all(|a| a.params.len() <= 3)
        && dom.matches("forall").count() + dom.matches("exists").count() <= 3;
    if small && let Ok(t) = GroundTask::new(&d, &p) {
        for o in &t.operators {
            if o.applicable(&t.init) {
                let _ = o.apply(&t.init);
            }
        }
        let _ = t.goals_met(&t.init);
    }
});
