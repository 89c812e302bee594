//! Property: printing a domain or problem and parsing the text again gives the same AST.

use nesypr::pddl::ast::*;
use nesypr::pddl::{Domain, Problem};
use proptest::prelude::*;

/// The fixed vocabulary the generated files use: predicate arities and constant names.
const ARITIES: [usize; 4] = [0, 1, 2, 3];
const CONSTANTS: [&str; 2] = ["c0", "c1"];
const PARAMS: [&str; 3] = ["x0", "x1", "x2"];
const TYPES: [&str; 3] = ["t0", "t1", "t2"];

fn type_ref() -> impl Strategy<Value = TypeRef> {
    prop_oneof![
        3 => prop::sample::select(vec!["object", "t0", "t1", "t2"]).prop_map(|t| TypeRef::Name(t.into())),
        1 => prop::sample::subsequence(TYPES.to_vec(), 1..=3)
            .prop_map(|v| TypeRef::Either(v.into_iter().map(String::from).collect())),
    ]
}

/// A term over the action parameters and the constants (or, in a problem, objects).
fn term(names: Vec<Term>) -> impl Strategy<Value = Term> {
    prop::sample::select(names)
}

fn atom(names: Vec<Term>) -> impl Strategy<Value = Atom> {
    (0..ARITIES.len()).prop_flat_map(move |p| {
        prop::collection::vec(term(names.clone()), ARITIES[p]).prop_map(move |args| Atom {
            predicate: format!("p{p}"),
            args,
        })
    })
}

fn typed_vars(prefix: &'static str) -> impl Strategy<Value = Vec<Typed>> {
    prop::collection::vec(type_ref(), 1..3).prop_map(move |tys| {
        tys.into_iter()
            .enumerate()
            .map(|(i, ty)| Typed {
                name: format!("{prefix}{i}"),
                ty,
            })
            .collect()
    })
}

fn formula(names: Vec<Term>) -> impl Strategy<Value = Formula> {
    let n2 = names.clone();
    let leaf = prop_oneof![
        4 => atom(names.clone()).prop_map(Formula::Atom),
        1 => (term(names.clone()), term(names)).prop_map(|(a, b)| Formula::Eq(a, b)),
    ];
    let _ = n2;
    leaf.prop_recursive(4, 24, 4, |inner| {
        prop_oneof![
            inner.clone().prop_map(|f| Formula::Not(Box::new(f))),
            prop::collection::vec(inner.clone(), 0..4).prop_map(Formula::And),
            prop::collection::vec(inner.clone(), 0..4).prop_map(Formula::Or),
            (inner.clone(), inner.clone())
                .prop_map(|(a, b)| Formula::Imply(Box::new(a), Box::new(b))),
            (typed_vars("q"), inner.clone()).prop_map(|(v, f)| Formula::Exists(v, Box::new(f))),
            (typed_vars("q"), inner).prop_map(|(v, f)| Formula::Forall(v, Box::new(f))),
        ]
    })
}

fn effect(names: Vec<Term>) -> impl Strategy<Value = Effect> {
    let leaf = prop_oneof![
        atom(names.clone()).prop_map(Effect::Add),
        atom(names.clone()).prop_map(Effect::Del),
    ];
    leaf.prop_recursive(3, 16, 4, move |inner| {
        prop_oneof![
            prop::collection::vec(inner.clone(), 0..4).prop_map(Effect::And),
            (typed_vars("e"), inner.clone()).prop_map(|(v, e)| Effect::Forall(v, Box::new(e))),
            (formula(names.clone()), inner).prop_map(|(c, e)| Effect::When(c, Box::new(e))),
        ]
    })
}

fn domain_terms() -> Vec<Term> {
    PARAMS
        .iter()
        .map(|p| Term::Var(p.to_string()))
        .chain(CONSTANTS.iter().map(|c| Term::Const(c.to_string())))
        .collect()
}

fn action(i: usize) -> impl Strategy<Value = Action> {
    (
        prop::collection::vec(type_ref(), 3),
        formula(domain_terms()),
        effect(domain_terms()),
        prop::option::of(0u32..10),
    )
        .prop_map(move |(tys, precondition, effect, cost)| Action {
            name: format!("a{i}"),
            params: PARAMS
                .iter()
                .zip(tys)
                .map(|(p, ty)| Typed {
                    name: p.to_string(),
                    ty,
                })
                .collect(),
            precondition,
            // A cost is only allowed at the top of an effect.
            effect: match cost {
                Some(n) => Effect::And(vec![effect, Effect::IncreaseCost(n)]),
                None => effect,
            },
        })
}

fn domain() -> impl Strategy<Value = Domain> {
    (
        prop::collection::vec(type_ref(), 3),
        prop::collection::vec(type_ref(), 2),
        prop::collection::vec(type_ref(), 6),
        (0usize..3).prop_flat_map(|n| (0..n).map(action).collect::<Vec<_>>()),
        any::<bool>(),
    )
        .prop_map(|(parents, ctys, ptys, actions, costs)| {
            let mut ptys = ptys.into_iter();
            Domain {
                name: "gen".into(),
                requirements: vec![":adl".into(), ":typing".into()],
                types: TYPES
                    .iter()
                    .zip(parents)
                    .map(|(t, parent)| TypeDecl {
                        name: t.to_string(),
                        parent,
                    })
                    .collect(),
                constants: CONSTANTS
                    .iter()
                    .zip(ctys)
                    .map(|(c, ty)| Typed {
                        name: c.to_string(),
                        ty,
                    })
                    .collect(),
                predicates: ARITIES
                    .iter()
                    .enumerate()
                    .map(|(i, &n)| Signature {
                        name: format!("p{i}"),
                        params: (0..n)
                            .map(|j| Typed {
                                name: format!("v{j}"),
                                ty: ptys.next().unwrap_or(TypeRef::Name(OBJECT.into())),
                            })
                            .collect(),
                    })
                    .collect(),
                functions: if costs {
                    vec![Signature {
                        name: "total-cost".into(),
                        params: vec![],
                    }]
                } else {
                    vec![]
                },
                actions,
                free_names: vec![],
            }
        })
}

fn problem_terms() -> Vec<Term> {
    ["c0", "o0", "o1"]
        .iter()
        .map(|c| Term::Const(c.to_string()))
        .collect()
}

fn problem() -> impl Strategy<Value = Problem> {
    (
        prop::collection::vec(atom(problem_terms()), 0..6),
        formula(problem_terms()),
        any::<bool>(),
    )
        .prop_map(|(init, goal, minimize_cost)| Problem {
            name: "gp".into(),
            domain: "gen".into(),
            objects: vec![
                Typed {
                    name: "o0".into(),
                    ty: TypeRef::Name("t0".into()),
                },
                Typed {
                    name: "o1".into(),
                    ty: TypeRef::Name(OBJECT.into()),
                },
            ],
            init: init
                .into_iter()
                .map(|a| Fact {
                    predicate: a.predicate,
                    args: a
                        .args
                        .into_iter()
                        .map(|t| match t {
                            Term::Const(c) | Term::Var(c) => c,
                        })
                        .collect(),
                })
                .collect(),
            numeric_init: vec![],
            goal,
            minimize_cost,
        })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    #[test]
    fn domain_print_parse_round_trip(d in domain()) {
        let text = d.to_string();
        let again = Domain::parse(&text, "printed.pddl").map_err(|e| TestCaseError::fail(format!("{e}\n{text}")))?;
        prop_assert_eq!(again, d);
    }

    #[test]
    fn problem_print_parse_round_trip(d in domain(), p in problem()) {
        let text = p.to_string();
        let again = Problem::parse(&text, "printed.pddl", &d).map_err(|e| TestCaseError::fail(format!("{e}\n{text}")))?;
        prop_assert_eq!(again, p);
    }
}
