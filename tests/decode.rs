//! The decoder on the real SmolLM2 tokenizer and model and real PDDL tasks: the plan
//! syntax tokenizes line by line; grammar-constrained decoding of arbitrary logits always
//! gives well-formed actions of the task; applicable-constrained decoding always gives an
//! executable plan; the contrastive two-branch loop runs on the model with forced tokens.

use nesypr::decode::{
    Advance, Automaton, Constraint, Decoded, Decoder, End, Mode, Rule, THETA, run::share_prompt,
};
use nesypr::model::generate::Stop;
use nesypr::model::gguf::GgufFile;
use nesypr::model::llama::{BlockHook, Model, RowInfo};
use nesypr::model::tokenizer::Tokenizer;
use nesypr::pddl::{Domain, GroundTask, Problem, Validation, parse_plan};

const END: &str = "<|im_end|>";

fn tokenizer() -> (GgufFile, Tokenizer) {
    let g = GgufFile::open(&nesypr::assets::default_gguf()).expect("default GGUF (tools/setup)");
    let t = Tokenizer::from_gguf(&g).expect("tokenizer");
    (g, t)
}

fn task(domain: &str, problem: &str) -> (Domain, Problem, GroundTask) {
    let dir = nesypr::assets::dir();
    let d = Domain::from_file(&dir.join(domain)).expect("domain");
    let p = Problem::from_file(&dir.join(problem), &d).expect("problem");
    let t = GroundTask::new(&d, &p).expect("ground");
    (d, p, t)
}

fn tasks() -> Vec<(String, GroundTask)> {
    let mut v = vec![];
    for (dom, dirs) in [
        ("pddlgym/minecraft.pddl", "pddlgym/minecraft_test"),
        ("pddlgym/rearrangement.pddl", "pddlgym/rearrangement_test"),
    ] {
        for i in 0..3 {
            let prob = format!("{dirs}/test_problem{i}.pddl");
            v.push((prob.clone(), task(dom, &prob).2));
        }
    }
    v
}

/// xorshift64*: deterministic logits without a dependency.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn logits(&mut self, out: &mut [f32]) {
        for x in out {
            *x = (self.next() >> 40) as f32 / (1u64 << 24) as f32 * 20.0 - 10.0;
        }
    }
}

fn line(task: &GroundTask, op: usize) -> String {
    let o = &task.operators[op];
    let mut s = task.schemas[o.schema as usize].name.clone();
    for &a in o.args.iter() {
        s.push(' ');
        s.push_str(&task.objects[a as usize]);
    }
    s.push('\n');
    s
}

#[test]
fn a_plan_tokenizes_as_its_lines_and_the_end_token() {
    let (_g, tok) = tokenizer();
    let end = tok.token_id(END).expect("<|im_end|>");
    assert_eq!(end, 2);
    let mut rng = Rng(7);
    for (name, t) in tasks() {
        // Random walks through the simulator: real executable plans of the task.
        for _ in 0..5 {
            let mut s = t.init.clone();
            let mut text = String::new();
            let mut tokens = vec![];
            for _ in 0..12 {
                let ops: Vec<usize> = t.applicable(&s).collect();
                if ops.is_empty() {
                    break;
                }
                let op = ops[(rng.next() % ops.len() as u64) as usize];
                let l = line(&t, op);
                tokens.extend(tok.encode(&l).unwrap());
                text.push_str(&l);
                s = t.operators[op].apply(&s);
            }
            text.push_str(END);
            tokens.push(end);
            assert_eq!(tok.encode(&text).unwrap(), tokens, "{name}: {text}");
        }
    }
}

/// Decodes with random logits through `mode`, returning the text and the lines.
fn random_decode(
    t: &GroundTask,
    a: &Automaton,
    tok: &Tokenizer,
    mode: Mode,
    rule: Rule,
    rng: &mut Rng,
) -> (String, Vec<u32>) {
    let vocab = tok.vocab_size();
    let mut c = Constraint::new(a, t, mode);
    let mut dec = Decoder::new(rule, vocab, 512);
    let mut logits = vec![0.0; rule.branches() * vocab];
    let (mut out, mut lines) = (vec![], vec![]);
    for _ in 0..400 {
        rng.logits(&mut logits);
        let x = dec.choose(&logits, Some(&mut c)).unwrap();
        match c.advance(x).unwrap() {
            Advance::End => return (tok.decode(&out).unwrap(), lines),
            Advance::Line(l) => lines.push(l),
            Advance::Token => {}
        }
        out.push(x);
        while let Some(f) = c.forced() {
            match c.advance(f).unwrap() {
                Advance::End => return (tok.decode(&out).unwrap(), lines),
                Advance::Line(l) => lines.push(l),
                Advance::Token => {}
            }
            out.push(f);
        }
    }
    // Cut at the last complete line.
    let text = tok.decode(&out).unwrap();
    let cut = text.rfind('\n').map_or(0, |i| i + 1);
    (text[..cut].to_owned(), lines)
}

#[test]
fn grammar_constrained_decoding_gives_well_formed_actions() {
    let (_g, tok) = tokenizer();
    let end = tok.token_id(END).unwrap();
    let mut rng = Rng(11);
    for (name, t) in tasks() {
        let a = Automaton::new(&t, &tok, end).unwrap();
        assert!(a.lines() >= t.operators.len(), "{name}");
        for rule in [Rule::Greedy, Rule::Contrastive { theta: THETA }] {
            for _ in 0..4 {
                let (text, lines) = random_decode(&t, &a, &tok, Mode::Grammar, rule, &mut rng);
                let steps = parse_plan(&text, &name).unwrap();
                assert_eq!(steps.len(), lines.len(), "{name}: {text}");
                for s in &steps {
                    // Every argument is an object of the parameter's type.
                    let si = t.schema_index(&s.action).expect("known action") as usize;
                    let params = &t.schemas[si].params;
                    assert_eq!(params.len(), s.args.len(), "{name}: {text}");
                    for (p, arg) in params.iter().zip(&s.args) {
                        let o = t.object_id(arg).expect("known object");
                        assert!(p.1.contains(&o), "{name}: {arg} is not a {}", p.0);
                    }
                }
            }
        }
    }
}

#[test]
fn applicable_constrained_decoding_gives_executable_plans() {
    let (_g, tok) = tokenizer();
    let end = tok.token_id(END).unwrap();
    let mut rng = Rng(13);
    for (name, t) in tasks() {
        let a = Automaton::new(&t, &tok, end).unwrap();
        for rule in [Rule::Greedy, Rule::Contrastive { theta: THETA }] {
            for _ in 0..4 {
                let (text, lines) = random_decode(&t, &a, &tok, Mode::Applicable, rule, &mut rng);
                let steps = parse_plan(&text, &name).unwrap();
                assert_eq!(steps.len(), lines.len());
                let v = t.validate(&steps, &name);
                assert!(v.failure.is_none(), "{name}: {text}\n{:?}", v.failure);
                assert_eq!(v.applied, steps.len());
            }
        }
    }
}

#[test]
fn a_disallowed_token_is_an_error_not_a_panic() {
    let (_g, tok) = tokenizer();
    let end = tok.token_id(END).unwrap();
    let (_d, _p, t) = task(
        "pddlgym/minecraft.pddl",
        "pddlgym/minecraft_test/test_problem0.pddl",
    );
    let a = Automaton::new(&t, &tok, end).unwrap();
    let mut c = Constraint::new(&a, &t, Mode::Grammar);
    let bad = tok.encode(" banana").unwrap()[0];
    assert!(!c.allowed().contains(&bad));
    assert!(c.advance(bad).is_err());
    // The end token is allowed at a line's start only.
    assert!(c.allowed().contains(&end));
    let first = c.allowed()[0];
    c.advance(first).unwrap();
    assert!(!c.allowed().contains(&end));
    assert!(c.advance(end).is_err());
}

/// Makes the second branch differ from the first without a memory module (tests/runtime.rs
/// runs the real R+ / R- branches): halves its hidden states after the first block.
struct Weaken;
impl BlockHook for Weaken {
    fn after_block(&mut self, layer: usize, rows: &[RowInfo], hidden: &mut [f32]) {
        let d = hidden.len() / rows.len().max(1);
        for (r, h) in rows.iter().zip(hidden.chunks_mut(d)) {
            if layer == 0 && r.seq == 1 {
                h.iter_mut().for_each(|x| *x *= 0.5);
            }
        }
    }
}

/// A plan decoded on `m` after `prompt`, with drafts of up to `draft` tokens (0: none).
fn run(
    m: &Model,
    tok: &Tokenizer,
    prompt: &[u32],
    rule: Rule,
    c: Option<&mut Constraint>,
    hook: &mut dyn BlockHook,
    draft: usize,
) -> Decoded {
    let stop = Stop {
        max_tokens: 40,
        tokens: tok.control_tokens().to_vec(),
    };
    let mut scratch = m.scratch_tail(64, 2, draft + 1);
    let mut dec = Decoder::new(rule, tok.vocab_size(), stop.max_tokens);
    dec.drafting(draft, prompt.len());
    let mut caches = share_prompt(m, &mut scratch, prompt, rule.branches(), 64, hook).unwrap();
    let mut refs: Vec<_> = caches.iter_mut().collect();
    let d = dec
        .run(m, &mut scratch, &mut refs, hook, c, &stop, &[prompt])
        .unwrap();
    // The end token, chosen or forced, is not among the tokens.
    let ended = usize::from(matches!(d.stop, End::Token(_)));
    assert!(d.tokens.len() + ended >= d.chosen + d.forced, "{d:?}");
    assert!(d.tokens.len() <= d.chosen + d.forced, "{d:?}");
    for cache in &caches {
        assert!(cache.len() >= prompt.len() && cache.len() <= prompt.len() + d.tokens.len());
    }
    d
}

/// The plan's complete lines, validated on `t`.
fn check(t: &GroundTask, tok: &Tokenizer, d: &Decoded) -> (String, Validation) {
    let text = tok.decode(&d.tokens).unwrap();
    let cut = text.rfind('\n').map_or(0, |i| i + 1);
    let steps = parse_plan(&text[..cut], "model").unwrap();
    let v = t.validate(&steps, "model");
    (text, v)
}

#[test]
fn the_decoding_loop_on_the_model() {
    let (g, tok) = tokenizer();
    let m = Model::load(&g, 2).unwrap();
    let end = tok.token_id(END).unwrap();
    let dir = nesypr::assets::dir();
    let (_d, _p, t) = task(
        "pddlgym/minecraft.pddl",
        "pddlgym/minecraft_test/test_problem0.pddl",
    );
    let problem =
        std::fs::read_to_string(dir.join("pddlgym/minecraft_test/test_problem0.pddl")).unwrap();
    let prompt = tok
        .encode(&format!(
            "<|im_start|>user\nWrite a plan, one action per line.\n{}<|im_end|>\n<|im_start|>assistant\n",
            &problem[..problem.len().min(700)]
        ))
        .unwrap();
    let a = Automaton::new(&t, &tok, end).unwrap();

    // Two equal branches in one batch with ϑ = 1 (V_head = {argmax p+}) decode exactly as
    // greedy on one branch: the shared prompt and the batch of two change nothing.
    let greedy = run(&m, &tok, &prompt, Rule::Greedy, None, &mut (), 0);
    let cp = run(
        &m,
        &tok,
        &prompt,
        Rule::Contrastive { theta: 1.0 },
        None,
        &mut (),
        0,
    );
    assert_eq!(greedy.tokens, cp.tokens);
    assert!(!greedy.tokens.is_empty());

    // Constrained greedy: forced tokens, fewer forward passes than tokens, and a plan of
    // well-formed (grammar) or executable (applicable) actions. The plan starts with the
    // first token of an allowed line, so that the model decodes at least one line: at the
    // root the end token is allowed too, and whether the bare base model prefers it to
    // every applicable line depends on the kernels' rounding (it does with AVX2's).
    for mode in [Mode::Grammar, Mode::Applicable] {
        let mut c = Constraint::new(&a, &t, mode);
        let first = *c.allowed().iter().find(|&&x| x != end).unwrap();
        c.advance(first).unwrap();
        let started: Vec<u32> = prompt.iter().copied().chain([first]).collect();
        let mut d = run(&m, &tok, &started, Rule::Greedy, Some(&mut c), &mut (), 0);
        assert!(
            d.forced > 0,
            "{mode:?}: no token was forced: {d:?} {:?}",
            tok.decode(&d.tokens)
        );
        assert!(d.forwards < d.tokens.len(), "{d:?}");
        d.tokens.insert(0, first);
        let (text, v) = check(&t, &tok, &d);
        assert!(text.contains('\n'), "{mode:?}: no whole line: {text:?}");
        if mode == Mode::Applicable {
            assert!(v.failure.is_none(), "{text}");
        }
    }

    // Closed loop: the first action only, then the loop stops.
    let ends_line: Box<[bool]> = (0..tok.vocab_size() as u32)
        .map(|t| tok.decode(&[t]).unwrap().contains('\n'))
        .collect();
    let stop = Stop {
        max_tokens: 40,
        tokens: tok.control_tokens().to_vec(),
    };
    let mut scratch = m.scratch(64, 1);
    let mut dec = Decoder::new(Rule::Greedy, tok.vocab_size(), stop.max_tokens);
    dec.stop_after_actions(ends_line, 1);
    let mut caches = share_prompt(&m, &mut scratch, &prompt, 1, 64, &mut ()).unwrap();
    let mut refs: Vec<_> = caches.iter_mut().collect();
    let mut c = Constraint::new(&a, &t, Mode::Grammar);
    let d = dec
        .run(
            &m,
            &mut scratch,
            &mut refs,
            &mut (),
            Some(&mut c),
            &stop,
            &[],
        )
        .unwrap();
    let text = tok.decode(&d.tokens).unwrap();
    assert_eq!(d.stop, End::Actions, "{text:?}");
    assert!(
        text.ends_with('\n') && text.matches('\n').count() == 1,
        "{text:?}"
    );

    // Contrastive with two different branches under the applicable constraint.
    let mut c = Constraint::new(&a, &t, Mode::Applicable);
    let d = run(
        &m,
        &tok,
        &prompt,
        Rule::Contrastive { theta: THETA },
        Some(&mut c),
        &mut Weaken,
        0,
    );
    let (text, v) = check(&t, &tok, &d);
    assert!(v.failure.is_none(), "{text}");
}

/// Drafts change no plan, only the passes it takes: every rule and constraint decodes the
/// same tokens with and without them (the CPU kernels give a row's logits to the bit
/// whatever the batch, tests/model.rs), and a prompt that holds the text the model copies
/// lets drafts through.
#[test]
fn drafts_change_no_plan_only_the_passes() {
    let (g, tok) = tokenizer();
    let m = Model::load(&g, 2).unwrap();
    let end = tok.token_id(END).unwrap();
    let (_d, _p, t) = task(
        "pddlgym/minecraft.pddl",
        "pddlgym/minecraft_test/test_problem0.pddl",
    );
    let a = Automaton::new(&t, &tok, end).unwrap();
    let lines: String = (0..4).map(|op| line(&t, op)).collect();
    let prompt = tok
        .encode(&format!(
            "<|im_start|>user\nRepeat these lines.\n{lines}<|im_end|>\n<|im_start|>assistant\n"
        ))
        .unwrap();
    let mut drafted = 0;
    for rule in [Rule::Greedy, Rule::Contrastive { theta: THETA }] {
        for mode in [None, Some(Mode::Grammar), Some(Mode::Applicable)] {
            let decode = |draft: usize| {
                let mut c = mode.map(|mode| Constraint::new(&a, &t, mode));
                run(&m, &tok, &prompt, rule, c.as_mut(), &mut Weaken, draft)
            };
            let (plain, fast) = (decode(0), decode(6));
            let why = format!("{rule:?} {mode:?}: {:?}", tok.decode(&plain.tokens));
            assert_eq!(plain.tokens, fast.tokens, "{why}");
            assert_eq!(plain.stop, fast.stop, "{why}");
            assert_eq!(plain.drafted, 0, "{why}");
            assert!(fast.forwards <= plain.forwards, "{why}: {fast:?}");
            drafted += fast.drafted;
        }
    }
    assert!(drafted > 0, "no draft was ever taken");
}
