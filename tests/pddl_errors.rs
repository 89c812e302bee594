//! One test per class of bad input: each error must name `file:line:col`, what was found
//! and what was expected.

use nesypr::pddl::{Domain, ParseError, Problem};

const DOMAIN: &str = "(define (domain d)
  (:requirements :strips :typing)
  (:types block place)
  (:predicates (on ?b - block ?p - place) (clear ?p - place))
  (:action put
    :parameters (?b - block ?p - place)
    :precondition (clear ?p)
    :effect (and (on ?b ?p) (not (clear ?p)))))
";

fn domain_err(src: &str) -> String {
    match Domain::parse(src, "bad.pddl") {
        Ok(_) => panic!("accepted:\n{src}"),
        Err(e) => e.to_string(),
    }
}

fn problem_err(src: &str) -> String {
    let d = Domain::parse(DOMAIN, "d.pddl").expect("the test domain parses");
    match Problem::parse(src, "p.pddl", &d) {
        Ok(_) => panic!("accepted:\n{src}"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn truncated_input() {
    let src = &DOMAIN[..DOMAIN.find("(not").expect("a delete")];
    let e = domain_err(src);
    assert_eq!(
        e,
        "bad.pddl:8:29: unexpected end of input, expected an effect: `(pred ...)`, `(not (pred ...))`, `(and`, `(forall`, `(when`, `(increase (total-cost) N)` or `()`"
    );
    let e = domain_err("");
    assert!(
        e.starts_with("bad.pddl:1:1: unexpected end of input, expected `(define`"),
        "{e}"
    );
}

#[test]
fn undeclared_type() {
    let e = domain_err(&DOMAIN.replace("?p - place)\n    :pre", "?p - spot)\n    :pre"));
    assert!(
        e.starts_with("bad.pddl:6:34: undeclared type `spot`, expected one of the declared types (object, block, place)"),
        "{e}"
    );
    let e = problem_err(
        "(define (problem p) (:domain d)\n (:objects a - block b - tabel)\n (:init) (:goal (and)))",
    );
    assert!(e.starts_with("p.pddl:2:26: undeclared type `tabel`"), "{e}");
}

#[test]
fn undeclared_predicate() {
    let e = domain_err(&DOMAIN.replace(":precondition (clear ?p)", ":precondition (free ?p)"));
    assert_eq!(
        e,
        "bad.pddl:7:20: undeclared predicate `free`, expected one of the declared predicates (on, clear)"
    );
    let e = problem_err(
        "(define (problem p) (:domain d) (:objects a - block b - place)\n (:init (clear b)\n  (holding a)) (:goal (on a b)))",
    );
    assert!(
        e.starts_with("p.pddl:3:4: undeclared predicate `holding`"),
        "{e}"
    );
}

#[test]
fn undeclared_object_and_variable() {
    let e = problem_err(
        "(define (problem p) (:domain d) (:objects a - block b - place)\n (:init (clear c))\n (:goal (on a b)))",
    );
    assert_eq!(
        e,
        "p.pddl:2:16: undeclared object `c`, expected a constant of the domain or an object of the problem"
    );
    let e = problem_err(
        "(define (problem p) (:domain d) (:objects a - block b - place)\n (:init (clear b))\n (:goal (on a x)))",
    );
    assert!(e.starts_with("p.pddl:3:15: undeclared object `x`"), "{e}");
    // A name in an action that is neither a constant nor declared by the problem.
    let d = Domain::parse(&DOMAIN.replace("(clear ?p)\n", "(clear table)\n"), "d.pddl")
        .expect("parses");
    let e = Problem::parse(
        "(define (problem p) (:domain d) (:objects a - block) (:init) (:goal (and)))",
        "p.pddl",
        &d,
    )
    .expect_err("`table` is undeclared")
    .to_string();
    assert!(
        e.starts_with("d.pddl:7:26: undeclared object `table`"),
        "{e}"
    );
    let e = domain_err(&DOMAIN.replace("(on ?b ?p)", "(on ?x ?p)"));
    assert!(
        e.starts_with("bad.pddl:8:22: undeclared variable `?x`"),
        "{e}"
    );
}

#[test]
fn arity_mismatch() {
    let e = domain_err(&DOMAIN.replace("(on ?b ?p)", "(on ?b)"));
    assert_eq!(e, "bad.pddl:8:19: `on` takes 2 argument(s), found 1");
    let e = problem_err(
        "(define (problem p) (:domain d) (:objects a - block b - place)\n (:init (clear b b))\n (:goal (on a b)))",
    );
    assert_eq!(e, "p.pddl:2:10: `clear` takes 1 argument(s), found 2");
}

#[test]
fn duplicate_definition() {
    let e = domain_err(&DOMAIN.replace(
        "(clear ?p - place))",
        "(clear ?p - place) (on ?x - block ?y - place))",
    ));
    assert_eq!(
        e,
        "bad.pddl:4:63: duplicate predicate `on`, expected a new name (first defined at bad.pddl:4:17)"
    );
    let e = domain_err(&DOMAIN.replace("(?b - block ?p - place)", "(?b - block ?b - place)"));
    assert!(
        e.starts_with("bad.pddl:6:29: duplicate variable `?b`"),
        "{e}"
    );
    let e = problem_err(
        "(define (problem p) (:domain d)\n (:objects a - block\n  a - place) (:init) (:goal (and)))",
    );
    assert_eq!(
        e,
        "p.pddl:3:3: duplicate object `a`, expected a new name (first defined at p.pddl:2:12)"
    );
    let e = domain_err(&format!(
        "{})",
        &DOMAIN[..DOMAIN.rfind(')').expect("end") - 1].replacen(
            "(:action put",
            "(:action put :parameters () :effect ())\n  (:action put",
            1
        )
    ));
    assert!(e.contains("duplicate action `put`"), "{e}");
}

#[test]
fn unexpected_token_and_unsupported() {
    let e = domain_err(
        "(define (domain d) (:predicates (p)) (:action a :parameters () :effect (assign (p) 1)))",
    );
    assert!(
        e.starts_with("bad.pddl:1:73: found `assign`, which this engine does not support"),
        "{e}"
    );
    let e = domain_err(
        "(define (domain d) (:predicates (p)) (:action a :parameters () :effect (when (p) (increase (total-cost) 1))))",
    );
    assert!(
        e.starts_with(
            "bad.pddl:1:83: found `increase`, which this engine does not support (a cost inside"
        ),
        "{e}"
    );
    let e = domain_err("(define (domain d) (:requirements :fluents))");
    assert!(
        e.starts_with("bad.pddl:1:35: found `:fluents`, which this engine does not support"),
        "{e}"
    );
    let e = domain_err("(define (domain d)) x");
    assert!(
        e.starts_with("bad.pddl:1:21: found `x`, expected the end of input"),
        "{e}"
    );
    // Deep nesting is refused, not a stack overflow.
    let deep = format!(
        "(define (domain d) (:predicates (p)) (:action a :parameters () :precondition {}(p){} :effect ()))",
        "(not ".repeat(5000),
        ")".repeat(5000)
    );
    assert!(domain_err(&deep).contains("nesting deeper than 200 levels"));
    assert!(matches!(
        Domain::from_file(std::path::Path::new("/nonexistent.pddl")),
        Err(ParseError::Io { .. })
    ));
}
