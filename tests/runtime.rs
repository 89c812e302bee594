//! The runtime on the real bundle (models/minecraft), the real GGUF and PDDLGym minecraft
//! test problems: a plan comes back validated with its latency split; feedback puts the
//! plan's procedures into the right bank, and a bank file reopens with them; a task whose
//! procedures match M- decodes two branches; bad requests are clear errors; drafts change no
//! plan.

use std::path::{Path, PathBuf};

use nesypr::bank::{Banks, Gram, Polarity, Shape};
use nesypr::bundle::Bundle;
use nesypr::decode::{Ablation, Mode};
use nesypr::pddl::ast::{Atom, Formula, Term};
use nesypr::pddl::{Domain, Problem};
use nesypr::runtime::{Runtime, RuntimeError, RuntimeOptions};

fn bundle() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("models/minecraft")
}

/// The banks of a memory bundle's runtime.
fn banks(rt: &Runtime) -> &Banks {
    rt.banks().expect("a memory bundle has banks")
}

fn minecraft(i: usize) -> (Domain, Problem) {
    let dir = nesypr::assets::dir();
    let d = Domain::from_file(&dir.join("pddlgym/minecraft.pddl")).expect("domain");
    let p = Problem::from_file(
        &dir.join(format!("pddlgym/minecraft_test/test_problem{i}.pddl")),
        &d,
    )
    .expect("problem");
    (d, p)
}

/// Short, executable plans: the applicable constraint (every line runs), few tokens.
fn options(banks: &Path) -> RuntimeOptions {
    RuntimeOptions {
        banks: Some(banks.to_path_buf()),
        constrain: Mode::Applicable,
        max_plan_tokens: 20,
        ..RuntimeOptions::default()
    }
}

#[test]
fn plan_feedback_and_a_reopened_bank_file() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("minecraft.bank");
    let (d, p0) = minecraft(0);
    let mut rt = Runtime::open(&bundle(), options(&file)).expect("runtime");
    assert!(banks(&rt).is_empty());

    let out = rt.plan(7, &d, &p0).expect("plan");
    assert!(out.tokens_out > 0 && out.tokens_out <= 20, "{out}");
    assert!(out.tokens_in > 400, "prefix + task: {}", out.tokens_in);
    let l = out.latency;
    assert!(l.prefill > l.reconstruct && !l.decode.is_zero(), "{l:?}");
    assert!(!l.memory.is_zero());
    assert_eq!(
        l.total(),
        l.ground + l.prefill + l.memory + l.reconstruct + l.decode
    );
    // Applicable decoding: every complete line executed (a last line may be cut by the
    // token budget).
    assert!(out.validation.steps > 0, "{out}");
    assert!(
        out.validation.applied + 1 >= out.actions.len(),
        "{out}\n{:?}",
        out.validation.failure
    );
    // Empty banks: R+ = R- = R, so one branch ran.
    assert_eq!((out.matched, out.branches), ((0, 0), 1));

    // Failure: R- (= R here) into M- of every layer, once.
    let report = rt.feedback(7, false).expect("feedback");
    assert_eq!(report.seq, 1);
    assert!(report.stored > 0);
    let layers = banks(&rt).shape().layers;
    let minus: Vec<Vec<Vec<u8>>> = (0..layers)
        .map(|l| {
            banks(&rt)
                .entries(l, Polarity::Minus)
                .map(<[u8]>::to_vec)
                .collect()
        })
        .collect();
    assert_eq!(minus.iter().map(Vec::len).sum::<usize>(), report.stored);
    assert!((0..layers).all(|l| banks(&rt).len(l, Polarity::Plus) == 0));
    let again = rt.feedback(7, false).unwrap_err();
    assert!(
        matches!(again, RuntimeError::UnknownTask { task: 7, .. }),
        "{again}"
    );
    assert!(again.to_string().contains("plan the task first"), "{again}");

    // Bad requests.
    let other = Domain::from_file(&nesypr::assets::dir().join("pddlgym/rearrangement.pddl"))
        .expect("rearrangement domain");
    let e = rt.plan(8, &other, &p0).unwrap_err();
    assert!(matches!(e, RuntimeError::UnknownDomain { .. }), "{e}");
    assert!(e.to_string().contains("minecraft"), "{e}");
    let mut stray = p0.clone();
    let Formula::And(goals) = &mut stray.goal else {
        panic!("minecraft goals are conjunctions")
    };
    goals.push(Formula::Atom(Atom {
        predicate: "agentat".into(),
        args: vec![Term::Const("nowhere".into())],
    }));
    let e = rt.plan(9, &d, &stray).unwrap_err();
    assert!(matches!(e, RuntimeError::Task { .. }), "{e}");
    assert!(
        e.to_string().contains("nowhere") && e.to_string().contains(":objects"),
        "{e}"
    );
    let mut big = p0.clone();
    let fact = big.init[0].clone();
    big.init.extend(std::iter::repeat_n(fact, 400));
    let e = rt.plan(10, &d, &big).unwrap_err();
    assert!(
        matches!(e, RuntimeError::TaskTooLong { max: 1024, .. }),
        "{e}"
    );
    drop(rt);

    // The file holds the update; the same task now matches M- exactly, and a related task
    // matches entries that differ from its own R, so its two branches run.
    let mut rt = Runtime::open(&bundle(), options(&file)).expect("reopen");
    for (l, entries) in minus.iter().enumerate() {
        let now: Vec<Vec<u8>> = banks(&rt)
            .entries(l, Polarity::Minus)
            .map(<[u8]>::to_vec)
            .collect();
        assert_eq!(&now, entries, "layer {l}");
    }
    assert_eq!(banks(&rt).seq(), 1);
    let (_, p1) = minecraft(1);
    let out = rt.plan(11, &d, &p1).expect("plan");
    let (matched_plus, matched_minus) = out.matched;
    assert_eq!(matched_plus, 0);
    assert_eq!(out.branches, if matched_minus > 0 { 2 } else { 1 }, "{out}");
    let report = rt.feedback(11, true).expect("feedback");
    assert_eq!(report.seq, 2);
    assert!(
        (0..layers)
            .map(|l| banks(&rt).len(l, Polarity::Plus))
            .sum::<usize>()
            > 0
    );
}

#[test]
fn a_bank_file_of_another_bundle_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("other.bank");
    let (b, _) = Bundle::open(&bundle(), None).unwrap();
    let m = &b.manifest.memory;
    let shape = Shape {
        units: m.units,
        unit_dim: m.unit_dim,
        chunks: m.chunks(),
        slots: m.slots,
        layers: m.layers.len(),
        capacity_plus: nesypr::runtime::DEFAULT_BANK_CAPACITY,
        capacity_minus: nesypr::runtime::DEFAULT_BANK_CAPACITY,
    };
    let gram = Gram::from_book(&b.weights.book_f32(), m.units, m.unit_dim).unwrap();
    drop(Banks::open(&file, &[7; 32], shape, gram, 0.95).unwrap());
    let e = Runtime::open(&bundle(), options(&file))
        .err()
        .expect("refused");
    assert!(e.to_string().contains("another bundle"), "{e}");
    // Options that cannot work are refused before anything loads.
    let bad = RuntimeOptions {
        ablation: Ablation::Full,
        without_book: true,
        ..RuntimeOptions::default()
    };
    let e = Runtime::open(&bundle(), bad).err().expect("refused");
    assert!(e.to_string().contains("without-cp"), "{e}");
}

/// Drafts on the CPU path change no plan: the same texts, problem after problem, with
/// feedback after each (so the banks, and from the second problem on the two contrastive
/// branches, evolve alike), the memory module reading R+ and R- in every pass.
#[test]
fn drafts_change_no_plan_of_the_runtime() {
    let opts = |draft| RuntimeOptions {
        max_plan_tokens: 48,
        max_draft: Some(draft),
        ..RuntimeOptions::default()
    };
    let (mut plain, mut fast) = (
        Runtime::open(&bundle(), opts(0)).unwrap(),
        Runtime::open(&bundle(), opts(4)).unwrap(),
    );
    let (mut drafted, mut contrastive) = (0, 0);
    for i in 0..4 {
        let (d, p) = minecraft(i);
        let (a, b) = (
            plain.plan(i as u64, &d, &p).unwrap(),
            fast.plan(i as u64, &d, &p).unwrap(),
        );
        assert_eq!((&a.text, a.branches), (&b.text, b.branches), "problem {i}");
        assert_eq!(a.drafted, 0);
        assert!(
            b.passes <= a.passes,
            "problem {i}: {} vs {} passes",
            b.passes,
            a.passes
        );
        drafted += b.drafted;
        contrastive += usize::from(b.branches == 2);
        for rt in [&mut plain, &mut fast] {
            rt.feedback(i as u64, a.success()).unwrap();
        }
    }
    assert!(drafted > 0, "no draft was ever taken");
    assert!(contrastive > 0, "no plan decoded two branches");
}
