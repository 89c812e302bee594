//! Tokens of PDDL text with their `line:col`, so that every later error can point at the
//! exact place. Names are lowercased here once (PDDL is case-insensitive), `;` comments
//! are dropped, and a `,` counts as white space (ALFWorld's domain, written for Fast
//! Downward, separates quantified variables with commas).

use std::sync::Arc;

use super::error::{ParseError, Pos};

/// One token: a parenthesis or a symbol (name, `?variable`, `:keyword`, number, `-`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Tok {
    Open,
    Close,
    Sym(String),
}

/// A token and where it starts.
#[derive(Debug, Clone)]
pub struct Token {
    pub tok: Tok,
    pub line: u32,
    pub col: u32,
}

/// The tokens of one file, plus the position just past its end (for truncated input).
pub struct Tokens {
    pub file: Arc<str>,
    pub toks: Vec<Token>,
    pub end_line: u32,
    pub end_col: u32,
}

impl Tokens {
    /// The position of token `i`, or the end of the file if `i` is past the last token.
    pub fn pos(&self, i: usize) -> Pos {
        match self.toks.get(i) {
            Some(t) => Pos::new(&self.file, t.line, t.col),
            None => Pos::new(&self.file, self.end_line, self.end_col),
        }
    }
}

/// Splits `src` into tokens. Fails only on a character that cannot start a symbol
/// (a control character other than white space).
pub fn lex(file: &Arc<str>, src: &str) -> Result<Tokens, ParseError> {
    let mut toks = Vec::with_capacity(src.len() / 4);
    let (mut line, mut col) = (1u32, 1u32);
    let mut chars = src.char_indices().peekable();
    while let Some(&(start, c)) = chars.peek() {
        match c {
            '\n' => {
                chars.next();
                line += 1;
                col = 1;
            }
            c if c.is_whitespace() || c == ',' => {
                chars.next();
                col += 1;
            }
            ';' => {
                while let Some(&(_, c)) = chars.peek() {
                    if c == '\n' {
                        break;
                    }
                    chars.next();
                }
            }
            '(' | ')' => {
                chars.next();
                let tok = if c == '(' { Tok::Open } else { Tok::Close };
                toks.push(Token { tok, line, col });
                col += 1;
            }
            c if c.is_control() => {
                return Err(ParseError::Unexpected {
                    pos: Pos::new(file, line, col),
                    found: format!("the control character {:?}", c),
                    expected: "a PDDL token".into(),
                });
            }
            _ => {
                let (tline, tcol) = (line, col);
                let mut end = start;
                while let Some(&(i, c)) = chars.peek() {
                    if c.is_whitespace() || c == '(' || c == ')' || c == ';' || c == ',' {
                        break;
                    }
                    if c.is_control() {
                        break;
                    }
                    end = i + c.len_utf8();
                    col += 1;
                    chars.next();
                }
                toks.push(Token {
                    tok: Tok::Sym(src[start..end].to_lowercase()),
                    line: tline,
                    col: tcol,
                });
            }
        }
    }
    Ok(Tokens {
        file: file.clone(),
        toks,
        end_line: line,
        end_col: col,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn positions_comments_and_case() {
        let f: Arc<str> = "t.pddl".into();
        let t = lex(&f, "(Define ; note\n  (X ?A,?b))").unwrap();
        let syms: Vec<_> = t.toks.iter().map(|t| t.tok.clone()).collect();
        assert_eq!(
            syms,
            vec![
                Tok::Open,
                Tok::Sym("define".into()),
                Tok::Open,
                Tok::Sym("x".into()),
                Tok::Sym("?a".into()),
                Tok::Sym("?b".into()),
                Tok::Close,
                Tok::Close
            ]
        );
        assert_eq!((t.toks[2].line, t.toks[2].col), (2, 3));
        assert_eq!((t.toks[5].line, t.toks[5].col), (2, 9));
        assert_eq!(t.pos(99).to_string(), "t.pddl:2:13");
    }
}
