//! A plan request's sections → a checked PDDL `Problem` of a served domain, through the PDDL
//! engine, so that a malformed fact gets the engine's error (what was found, what was
//! expected, where) instead of a guess of ours.

use crate::pddl::{Domain, ParseError, Problem};

use super::payload::{DOMAIN_MAX, GOAL_MAX, INIT_MAX, OBJECTS_MAX, PlanRequest, Status, used};

/// Why a request was refused before planning. Each maps to the response `Status` it gets.
#[derive(Debug, thiserror::Error)]
pub enum RequestError {
    #[error("{field} length {len} exceeds its {max}-byte array")]
    Oversized {
        field: &'static str,
        len: u32,
        max: usize,
    },
    #[error("{field} is not UTF-8 (byte {at})")]
    NotUtf8 { field: &'static str, at: usize },
    #[error(
        "{field} is not a balanced PDDL section: {what} at byte {at} (a section is what stands inside `({field} ...)`)"
    )]
    Unbalanced {
        field: &'static str,
        what: &'static str,
        at: usize,
    },
    #[error("unknown domain `{name}`, this daemon serves: {served}")]
    UnknownDomain { name: String, served: String },
    #[error(
        "task {task}: the request's problem is not valid PDDL for its domain (in the assembled problem, {lines}): {source}"
    )]
    Pddl {
        task: u64,
        /// Where each section sits in the assembled problem text.
        lines: String,
        #[source]
        source: Box<ParseError>,
    },
}

impl RequestError {
    /// The response status a client sees for this refusal.
    pub fn status(&self) -> Status {
        match self {
            RequestError::Oversized { .. } => Status::Oversized,
            RequestError::UnknownDomain { .. } => Status::UnknownDomain,
            _ => Status::Malformed,
        }
    }
}

/// The text of one request, borrowed from the shared-memory payload.
#[derive(Debug, Clone, Copy)]
pub struct Sections<'a> {
    pub task_id: u64,
    pub domain: &'a str,
    pub objects: &'a str,
    pub init: &'a str,
    pub goal: &'a str,
}

fn field<'a>(
    name: &'static str,
    src: &'a [u8],
    len: u32,
    max: usize,
) -> Result<&'a str, RequestError> {
    let bytes = used(src, len).ok_or(RequestError::Oversized {
        field: name,
        len,
        max,
    })?;
    let text = std::str::from_utf8(bytes).map_err(|e| RequestError::NotUtf8 {
        field: name,
        at: e.valid_up_to(),
    })?;
    Ok(text)
}

/// A section must not close a parenthesis it did not open (it would end its own section and
/// write into the problem around it), nor leave one open.
fn balanced(name: &'static str, text: &str) -> Result<(), RequestError> {
    let mut depth = 0usize;
    let mut comment = false;
    for (at, b) in text.bytes().enumerate() {
        match b {
            b'\n' => comment = false,
            _ if comment => {}
            b';' => comment = true,
            b'(' => depth += 1,
            b')' if depth == 0 => {
                return Err(RequestError::Unbalanced {
                    field: name,
                    what: "`)` closes nothing",
                    at,
                });
            }
            b')' => depth -= 1,
            _ => {}
        }
    }
    if depth > 0 {
        return Err(RequestError::Unbalanced {
            field: name,
            what: "`(` left open",
            at: text.len(),
        });
    }
    Ok(())
}

impl<'a> Sections<'a> {
    /// Reads and checks the request's fields (lengths, UTF-8, balance).
    pub fn of(r: &'a PlanRequest) -> Result<Self, RequestError> {
        let s = Sections {
            task_id: r.task_id,
            domain: field("domain name", &r.domain, r.domain_len, DOMAIN_MAX)?,
            objects: field(":objects", &r.objects, r.objects_len, OBJECTS_MAX)?,
            init: field(":init", &r.init, r.init_len, INIT_MAX)?,
            goal: field(":goal", &r.goal, r.goal_len, GOAL_MAX)?,
        };
        balanced(":objects", s.objects)?;
        balanced(":init", s.init)?;
        balanced(":goal", s.goal)?;
        Ok(s)
    }

    /// The served domain this request names (`domains` in serving order).
    pub fn domain_in<'d>(
        &self,
        domains: &'d [Domain],
    ) -> Result<(usize, &'d Domain), RequestError> {
        domains
            .iter()
            .enumerate()
            .find(|(_, d)| d.name == self.domain)
            .ok_or_else(|| RequestError::UnknownDomain {
                name: self.domain.into(),
                served: domains
                    .iter()
                    .map(|d| d.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", "),
            })
    }

    /// The problem these sections make with `domain`, parsed and checked by the PDDL engine.
    pub fn problem(&self, domain: &Domain) -> Result<Problem, RequestError> {
        let mut text = String::with_capacity(
            128 + self.objects.len() + self.init.len() + self.goal.len() + domain.name.len(),
        );
        // The last line written so far: the `(define ...` line.
        let mut line = 1usize;
        let mut lines = |text: &mut String, head: &str, body: &str| {
            text.push_str(head);
            text.push('\n');
            let first = line + 2;
            let last = first + body.matches('\n').count();
            text.push_str(body);
            text.push_str("\n)\n");
            line = last + 1;
            if first == last {
                format!("{first}")
            } else {
                format!("{first}-{last}")
            }
        };
        text.push_str(&format!(
            "(define (problem task-{}) (:domain {})\n",
            self.task_id, domain.name
        ));
        let objects = lines(&mut text, "(:objects", self.objects);
        let init = lines(&mut text, "(:init", self.init);
        let goal = lines(&mut text, "(:goal", self.goal);
        text.push(')');
        Problem::parse(&text, "request", domain).map_err(|source| RequestError::Pddl {
            task: self.task_id,
            lines: format!(":objects is on lines {objects}, :init on {init}, :goal on {goal}"),
            source: Box::new(source),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ipc::payload::zero_in_place;
    use std::mem::MaybeUninit;

    const DOMAIN: &str = "(define (domain d) (:requirements :strips :typing) (:types t)
        (:predicates (p ?x - t) (q ?x - t))
        (:action a :parameters (?x - t) :precondition (p ?x) :effect (q ?x)))";

    fn request(objects: &str, init: &str, goal: &str) -> Box<MaybeUninit<PlanRequest>> {
        let mut slot = Box::new(MaybeUninit::<PlanRequest>::uninit());
        zero_in_place(&mut slot)
            .fill(3, "d", objects, init, goal)
            .unwrap();
        slot
    }

    fn problem(objects: &str, init: &str, goal: &str) -> Result<Problem, RequestError> {
        let d = Domain::parse(DOMAIN, "d.pddl").unwrap();
        let slot = request(objects, init, goal);
        // SAFETY: `request` initialized it.
        let r = unsafe { slot.assume_init_ref() };
        let s = Sections::of(r)?;
        let (i, dom) = s.domain_in(std::slice::from_ref(&d))?;
        assert_eq!(i, 0);
        s.problem(dom)
    }

    #[test]
    fn a_request_becomes_the_problem_it_describes() {
        let p = problem("a b - t", "(p a)\n(p b) ; both", "(and (q a) (q b))").unwrap();
        assert_eq!(p.objects.len(), 2);
        assert_eq!(p.init.len(), 2);
        assert_eq!(p.goal.conjuncts().len(), 2);
    }

    #[test]
    fn malformed_sections_get_the_engines_errors() {
        let e = problem("a - t", "(p a)\n(p c)", "(q a)").unwrap_err();
        let msg = e.to_string();
        assert!(msg.contains("undeclared object `c`"), "{msg}");
        // :objects on line 3, :init on 6-7: the error points at line 7.
        assert!(
            msg.contains(":init on 6-7") && msg.contains("request:7:"),
            "{msg}"
        );
        assert_eq!(e.status(), Status::Malformed);
        let e = problem("a - t", "(r a)", "(q a)").unwrap_err();
        assert!(e.to_string().contains("undeclared predicate `r`"), "{e}");
    }

    #[test]
    fn a_section_cannot_escape_into_the_problem() {
        let e = problem("a - t) (:init (p a)", "", "(q a)").unwrap_err();
        assert!(
            matches!(
                e,
                RequestError::Unbalanced {
                    field: ":objects",
                    at: 5,
                    ..
                }
            ),
            "{e}"
        );
        let e = problem("a - t", "(p a", "(q a)").unwrap_err();
        assert!(
            matches!(e, RequestError::Unbalanced { field: ":init", .. }),
            "{e}"
        );
        // A parenthesis in a comment does not count.
        problem("a - t ; (", "(p a)", "(q a)").unwrap();
    }

    #[test]
    fn bad_lengths_bytes_and_domains_are_refused() {
        let mut slot = request("a - t", "(p a)", "(q a)");
        // SAFETY: initialized by `request`.
        let r = unsafe { slot.assume_init_mut() };
        r.goal_len = GOAL_MAX as u32 + 1;
        let e = Sections::of(r).unwrap_err();
        assert_eq!(e.status(), Status::Oversized);
        r.goal_len = 5;
        r.init[1] = 0xff;
        assert!(matches!(
            Sections::of(r).unwrap_err(),
            RequestError::NotUtf8 {
                field: ":init",
                at: 1
            }
        ));
        r.init[1] = b'p';
        r.domain[0] = b'x';
        let d = Domain::parse(DOMAIN, "d.pddl").unwrap();
        let e = Sections::of(r)
            .unwrap()
            .domain_in(std::slice::from_ref(&d))
            .unwrap_err();
        assert_eq!(e.status(), Status::UnknownDomain);
        assert!(e.to_string().contains("serves: d"), "{e}");
    }
}
