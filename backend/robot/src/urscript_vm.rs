//! An interpreter for the URScript subset our servo program uses: the controller emulator
//! (`ursim::controller`) runs `urscript/surgmoe_servo.script` itself, not a copy of its behaviour.
//!
//! The subset: `def` and `thread` definitions, `run`/`join`, assignment (also to a list element),
//! `if`/`elif`/`else`, `while`, `return`, arithmetic, comparisons (IEEE semantics, so `x != x` is
//! the NaN test), `and`/`or`/`not`, lists and indexing, numbers, booleans and strings. Builtins the
//! VM computes itself: `norm`, `sqrt`, `floor`, `fabs`;
//! everything else (`read_input_integer_register`, `servoj`, `stopj`, `sync`, …) goes to the
//! [`ScriptHost`], which says whether the call returns, ends the thread's cycle or blocks (runs
//! again next cycle, as a decelerating `stopj` does). Anything outside the
//! subset is a [`VmError`] naming the line, at load time where possible.
//!
//! The program is compiled to a small stack machine; each thread keeps its own program counter and
//! stack, so `sync()` inside nested loops simply suspends the thread until the next controller
//! cycle. Threads run in a fixed order each cycle (deterministic).

use std::collections::BTreeMap;

/// A URScript value.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    Int(i64),
    Float(f64),
    Bool(bool),
    Str(String),
    List(Vec<Value>),
    /// A thread started with `run`.
    Thread(usize),
    None,
}

impl Value {
    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Value::Int(i) => Some(*i as f64),
            Value::Float(f) => Some(*f),
            Value::Bool(b) => Some(f64::from(u8::from(*b))),
            _ => None,
        }
    }

    pub fn as_i64(&self) -> Option<i64> {
        match self {
            Value::Int(i) => Some(*i),
            Value::Float(f) if f.fract() == 0.0 && f.is_finite() => Some(*f as i64),
            Value::Bool(b) => Some(i64::from(*b)),
            _ => None,
        }
    }

    /// A list of numbers (a pose or joint vector).
    pub fn as_vector(&self) -> Option<Vec<f64>> {
        match self {
            Value::List(items) => items.iter().map(Value::as_f64).collect(),
            _ => None,
        }
    }

    fn truthy(&self, line: usize) -> Result<bool, VmError> {
        match self {
            Value::Bool(b) => Ok(*b),
            other => Err(VmError::at(line, format!("{other:?} is not a boolean"))),
        }
    }
}

/// What a controller call did.
#[derive(Debug, Clone, PartialEq)]
pub enum Called {
    /// The call returned; the thread goes on.
    Value(Value),
    /// The call returned and ends the thread's cycle (`sync`, `servoj`, …).
    EndOfCycle(Value),
    /// The call has not finished (a `stopj` still decelerating): the thread's cycle ends and
    /// the same call runs again, with the same arguments, next cycle.
    Blocked,
}

/// The robot side of the program: registers, motion, I/O.
pub trait ScriptHost {
    /// Executes builtin `name`; an unknown name is an error naming it.
    fn call(&mut self, name: &str, args: &[Value]) -> Result<Called, String>;
}

/// A program that cannot be loaded or failed while running (the controller stops it).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("URScript line {line}: {message}")]
pub struct VmError {
    pub line: usize,
    pub message: String,
}

impl VmError {
    fn at(line: usize, message: impl Into<String>) -> VmError {
        VmError {
            line,
            message: message.into(),
        }
    }
}

// ---- lexing ---------------------------------------------------------------------------------

#[derive(Debug, Clone, PartialEq)]
enum Token {
    Name(String),
    Int(i64),
    Float(f64),
    Str(String),
    Op(&'static str),
    Newline,
}

const OPERATORS: [&str; 18] = [
    "==", "!=", "<=", ">=", "+", "-", "*", "/", "%", "<", ">", "=", "(", ")", "[", "]", ",", ":",
];

fn lex(text: &str) -> Result<Vec<(Token, usize)>, VmError> {
    let mut tokens = Vec::new();
    for (n, raw) in text.lines().enumerate() {
        let line = n + 1;
        let chars: Vec<char> = raw.chars().collect();
        let mut i = 0;
        while i < chars.len() {
            let c = chars[i];
            if c == '#' {
                break;
            }
            if c.is_whitespace() {
                i += 1;
                continue;
            }
            if c.is_ascii_digit()
                || (c == '.' && chars.get(i + 1).is_some_and(char::is_ascii_digit))
            {
                let start = i;
                while i < chars.len()
                    && (chars[i].is_ascii_alphanumeric()
                        || chars[i] == '.'
                        || ((chars[i] == '-' || chars[i] == '+')
                            && matches!(chars[i - 1], 'e' | 'E')))
                {
                    i += 1;
                }
                let word: String = chars[start..i].iter().collect();
                let token = if word.contains(['.', 'e', 'E']) {
                    Token::Float(
                        word.parse()
                            .map_err(|_| VmError::at(line, format!("bad number {word:?}")))?,
                    )
                } else {
                    Token::Int(
                        word.parse()
                            .map_err(|_| VmError::at(line, format!("bad number {word:?}")))?,
                    )
                };
                tokens.push((token, line));
                continue;
            }
            if c.is_alphabetic() || c == '_' {
                let start = i;
                while i < chars.len() && (chars[i].is_alphanumeric() || chars[i] == '_') {
                    i += 1;
                }
                tokens.push((Token::Name(chars[start..i].iter().collect()), line));
                continue;
            }
            if c == '"' {
                let start = i + 1;
                i += 1;
                while i < chars.len() && chars[i] != '"' {
                    i += 1;
                }
                if i >= chars.len() {
                    return Err(VmError::at(line, "unterminated string"));
                }
                tokens.push((Token::Str(chars[start..i].iter().collect()), line));
                i += 1;
                continue;
            }
            let rest: String = chars[i..chars.len().min(i + 2)].iter().collect();
            let op = OPERATORS
                .iter()
                .find(|op| rest.starts_with(**op))
                .ok_or_else(|| VmError::at(line, format!("unexpected character {c:?}")))?;
            tokens.push((Token::Op(op), line));
            i += op.len();
        }
        tokens.push((Token::Newline, line));
    }
    Ok(tokens)
}

// ---- parsing --------------------------------------------------------------------------------

#[derive(Debug, Clone, PartialEq)]
enum Expr {
    Const(Value),
    Var(String),
    List(Vec<Expr>),
    Index(Box<Expr>, Box<Expr>),
    Call(String, Vec<Expr>),
    Run(String),
    Not(Box<Expr>),
    Neg(Box<Expr>),
    Binary(&'static str, Box<Expr>, Box<Expr>),
}

#[derive(Debug, Clone, PartialEq)]
enum Stmt {
    Assign(String, Option<Expr>, Expr, usize),
    Expr(Expr, usize),
    If(Vec<(Expr, Vec<Stmt>)>, Vec<Stmt>, usize),
    While(Expr, Vec<Stmt>, usize),
    Def(String, Vec<String>, Vec<Stmt>),
    Thread(String, Vec<Stmt>),
    Return(Option<Expr>, usize),
    Join(Expr, usize),
}

struct Parser {
    tokens: Vec<(Token, usize)>,
    at: usize,
}

impl Parser {
    fn peek(&self) -> Option<&Token> {
        self.tokens.get(self.at).map(|(t, _)| t)
    }

    fn line(&self) -> usize {
        self.tokens
            .get(self.at)
            .or(self.tokens.last())
            .map_or(0, |(_, l)| *l)
    }

    fn next(&mut self) -> Option<Token> {
        let token = self.tokens.get(self.at).map(|(t, _)| t.clone());
        self.at += 1;
        token
    }

    fn error<T>(&self, message: impl Into<String>) -> Result<T, VmError> {
        Err(VmError::at(self.line(), message))
    }

    fn is_op(&self, op: &str) -> bool {
        matches!(self.peek(), Some(Token::Op(o)) if *o == op)
    }

    fn is_name(&self, name: &str) -> bool {
        matches!(self.peek(), Some(Token::Name(n)) if n == name)
    }

    fn expect_op(&mut self, op: &str) -> Result<(), VmError> {
        if self.is_op(op) {
            self.at += 1;
            Ok(())
        } else {
            self.error(format!("expected {op:?}, found {:?}", self.peek()))
        }
    }

    fn name(&mut self) -> Result<String, VmError> {
        match self.next() {
            Some(Token::Name(n)) => Ok(n),
            other => {
                self.at -= 1;
                self.error(format!("expected a name, found {other:?}"))
            }
        }
    }

    fn skip_newlines(&mut self) {
        while self.peek() == Some(&Token::Newline) {
            self.at += 1;
        }
    }

    fn end_of_statement(&mut self) -> Result<(), VmError> {
        match self.next() {
            Some(Token::Newline) | None => Ok(()),
            other => {
                self.at -= 1;
                self.error(format!("unexpected {other:?} after the statement"))
            }
        }
    }

    /// Statements until one of `stops` (a keyword at the start of a statement).
    fn block(&mut self, stops: &[&str]) -> Result<Vec<Stmt>, VmError> {
        let mut body = Vec::new();
        loop {
            self.skip_newlines();
            match self.peek() {
                None => return Ok(body),
                Some(Token::Name(n)) if stops.contains(&n.as_str()) => return Ok(body),
                _ => body.push(self.statement()?),
            }
        }
    }

    fn statement(&mut self) -> Result<Stmt, VmError> {
        let line = self.line();
        if self.is_name("def") || self.is_name("thread") {
            let thread = self.is_name("thread");
            self.at += 1;
            let name = self.name()?;
            self.expect_op("(")?;
            let mut params = Vec::new();
            while !self.is_op(")") {
                params.push(self.name()?);
                if !self.is_op(")") {
                    self.expect_op(",")?;
                }
            }
            self.expect_op(")")?;
            self.expect_op(":")?;
            let body = self.block(&["end"])?;
            self.expect_keyword("end")?;
            if thread {
                if !params.is_empty() {
                    return Err(VmError::at(line, "a thread takes no parameters"));
                }
                return Ok(Stmt::Thread(name, body));
            }
            return Ok(Stmt::Def(name, params, body));
        }
        if self.is_name("if") {
            self.at += 1;
            let mut branches = Vec::new();
            let cond = self.expr()?;
            self.expect_op(":")?;
            let body = self.block(&["elif", "else", "end"])?;
            branches.push((cond, body));
            let mut otherwise = Vec::new();
            loop {
                if self.is_name("elif") {
                    self.at += 1;
                    let cond = self.expr()?;
                    self.expect_op(":")?;
                    let body = self.block(&["elif", "else", "end"])?;
                    branches.push((cond, body));
                } else if self.is_name("else") {
                    self.at += 1;
                    self.expect_op(":")?;
                    otherwise = self.block(&["end"])?;
                } else {
                    self.expect_keyword("end")?;
                    return Ok(Stmt::If(branches, otherwise, line));
                }
            }
        }
        if self.is_name("while") {
            self.at += 1;
            let cond = self.expr()?;
            self.expect_op(":")?;
            let body = self.block(&["end"])?;
            self.expect_keyword("end")?;
            return Ok(Stmt::While(cond, body, line));
        }
        if self.is_name("return") {
            self.at += 1;
            let value = if self.peek() == Some(&Token::Newline) {
                None
            } else {
                Some(self.expr()?)
            };
            self.end_of_statement()?;
            return Ok(Stmt::Return(value, line));
        }
        if self.is_name("join") {
            self.at += 1;
            let handle = self.expr()?;
            self.end_of_statement()?;
            return Ok(Stmt::Join(handle, line));
        }
        for unsupported in [
            "global",
            "local",
            "kill",
            "for",
            "enter_critical",
            "exit_critical",
        ] {
            if self.is_name(unsupported) {
                return self.error(format!(
                    "`{unsupported}` is outside the emulator's URScript subset"
                ));
            }
        }
        // An assignment or an expression statement.
        if let Some(Token::Name(name)) = self.peek().cloned() {
            let save = self.at;
            self.at += 1;
            let index = if self.is_op("[") {
                self.at += 1;
                let index = self.expr()?;
                self.expect_op("]")?;
                Some(index)
            } else {
                None
            };
            if self.is_op("=") {
                self.at += 1;
                let value = self.expr()?;
                self.end_of_statement()?;
                return Ok(Stmt::Assign(name, index, value, line));
            }
            self.at = save;
        }
        let expr = self.expr()?;
        self.end_of_statement()?;
        Ok(Stmt::Expr(expr, line))
    }

    fn expect_keyword(&mut self, keyword: &str) -> Result<(), VmError> {
        if self.is_name(keyword) {
            self.at += 1;
            self.end_of_statement()
        } else {
            self.error(format!("expected `{keyword}`, found {:?}", self.peek()))
        }
    }

    fn expr(&mut self) -> Result<Expr, VmError> {
        self.or()
    }

    fn or(&mut self) -> Result<Expr, VmError> {
        let mut left = self.and()?;
        while self.is_name("or") {
            self.at += 1;
            left = Expr::Binary("or", Box::new(left), Box::new(self.and()?));
        }
        Ok(left)
    }

    fn and(&mut self) -> Result<Expr, VmError> {
        let mut left = self.not()?;
        while self.is_name("and") {
            self.at += 1;
            left = Expr::Binary("and", Box::new(left), Box::new(self.not()?));
        }
        Ok(left)
    }

    fn not(&mut self) -> Result<Expr, VmError> {
        if self.is_name("not") {
            self.at += 1;
            return Ok(Expr::Not(Box::new(self.not()?)));
        }
        self.comparison()
    }

    fn comparison(&mut self) -> Result<Expr, VmError> {
        let left = self.sum()?;
        for op in ["==", "!=", "<=", ">=", "<", ">"] {
            if self.is_op(op) {
                self.at += 1;
                return Ok(Expr::Binary(op, Box::new(left), Box::new(self.sum()?)));
            }
        }
        Ok(left)
    }

    fn sum(&mut self) -> Result<Expr, VmError> {
        let mut left = self.product()?;
        loop {
            let op = if self.is_op("+") {
                "+"
            } else if self.is_op("-") {
                "-"
            } else {
                return Ok(left);
            };
            self.at += 1;
            left = Expr::Binary(op, Box::new(left), Box::new(self.product()?));
        }
    }

    fn product(&mut self) -> Result<Expr, VmError> {
        let mut left = self.unary()?;
        loop {
            let op = ["*", "/", "%"].into_iter().find(|op| self.is_op(op));
            let Some(op) = op else { return Ok(left) };
            self.at += 1;
            left = Expr::Binary(op, Box::new(left), Box::new(self.unary()?));
        }
    }

    fn unary(&mut self) -> Result<Expr, VmError> {
        if self.is_op("-") {
            self.at += 1;
            return Ok(Expr::Neg(Box::new(self.unary()?)));
        }
        let mut expr = self.atom()?;
        while self.is_op("[") {
            self.at += 1;
            let index = self.expr()?;
            self.expect_op("]")?;
            expr = Expr::Index(Box::new(expr), Box::new(index));
        }
        Ok(expr)
    }

    fn atom(&mut self) -> Result<Expr, VmError> {
        match self.next() {
            Some(Token::Int(i)) => Ok(Expr::Const(Value::Int(i))),
            Some(Token::Float(f)) => Ok(Expr::Const(Value::Float(f))),
            Some(Token::Str(s)) => Ok(Expr::Const(Value::Str(s))),
            Some(Token::Op("(")) => {
                let inner = self.expr()?;
                self.expect_op(")")?;
                Ok(inner)
            }
            Some(Token::Op("[")) => {
                let mut items = Vec::new();
                while !self.is_op("]") {
                    items.push(self.expr()?);
                    if !self.is_op("]") {
                        self.expect_op(",")?;
                    }
                }
                self.expect_op("]")?;
                Ok(Expr::List(items))
            }
            Some(Token::Name(name)) => match name.as_str() {
                "True" => Ok(Expr::Const(Value::Bool(true))),
                "False" => Ok(Expr::Const(Value::Bool(false))),
                "run" => {
                    let thread = self.name()?;
                    self.expect_op("(")?;
                    self.expect_op(")")?;
                    Ok(Expr::Run(thread))
                }
                _ if self.is_op("(") => {
                    self.at += 1;
                    let mut args = Vec::new();
                    while !self.is_op(")") {
                        args.push(self.expr()?);
                        if !self.is_op(")") {
                            self.expect_op(",")?;
                        }
                    }
                    self.expect_op(")")?;
                    Ok(Expr::Call(name, args))
                }
                _ => Ok(Expr::Var(name)),
            },
            other => {
                self.at -= 1;
                self.error(format!("expected a value, found {other:?}"))
            }
        }
    }
}

// ---- compiling --------------------------------------------------------------------------------

#[derive(Debug, Clone, PartialEq)]
enum Op {
    Push(Value),
    Load(String),
    Store(String),
    StoreIndex(String),
    Index,
    MakeList(usize),
    Not,
    Neg,
    Binary(&'static str),
    /// A call: a user function (jump) or a builtin (the VM's or the controller's).
    Call(String, usize),
    Run(String),
    Join,
    Pop,
    Jump(usize),
    JumpIfFalse(usize),
    /// `and`/`or` short circuit: jump keeping the value when it decides.
    JumpIfFalseKeep(usize),
    JumpIfTrueKeep(usize),
    Return,
}

#[derive(Debug, Clone)]
struct Function {
    params: Vec<String>,
    entry: usize,
}

#[derive(Debug, Clone, Default)]
struct Compiled {
    code: Vec<Op>,
    lines: Vec<usize>,
    functions: BTreeMap<String, Function>,
    threads: BTreeMap<String, usize>,
}

impl Compiled {
    fn emit(&mut self, op: Op, line: usize) -> usize {
        self.code.push(op);
        self.lines.push(line);
        self.code.len() - 1
    }

    fn patch(&mut self, at: usize, target: usize) {
        match &mut self.code[at] {
            Op::Jump(t) | Op::JumpIfFalse(t) | Op::JumpIfFalseKeep(t) | Op::JumpIfTrueKeep(t) => {
                *t = target;
            }
            _ => {}
        }
    }

    fn expr(&mut self, expr: &Expr, line: usize) {
        match expr {
            Expr::Const(v) => {
                self.emit(Op::Push(v.clone()), line);
            }
            Expr::Var(name) => {
                self.emit(Op::Load(name.clone()), line);
            }
            Expr::List(items) => {
                for item in items {
                    self.expr(item, line);
                }
                self.emit(Op::MakeList(items.len()), line);
            }
            Expr::Index(list, index) => {
                self.expr(list, line);
                self.expr(index, line);
                self.emit(Op::Index, line);
            }
            Expr::Call(name, args) => {
                for arg in args {
                    self.expr(arg, line);
                }
                self.emit(Op::Call(name.clone(), args.len()), line);
            }
            Expr::Run(thread) => {
                self.emit(Op::Run(thread.clone()), line);
            }
            Expr::Not(inner) => {
                self.expr(inner, line);
                self.emit(Op::Not, line);
            }
            Expr::Neg(inner) => {
                self.expr(inner, line);
                self.emit(Op::Neg, line);
            }
            Expr::Binary(op @ ("and" | "or"), left, right) => {
                self.expr(left, line);
                let jump = if *op == "and" {
                    self.emit(Op::JumpIfFalseKeep(0), line)
                } else {
                    self.emit(Op::JumpIfTrueKeep(0), line)
                };
                self.emit(Op::Pop, line);
                self.expr(right, line);
                let end = self.code.len();
                self.patch(jump, end);
            }
            Expr::Binary(op, left, right) => {
                self.expr(left, line);
                self.expr(right, line);
                self.emit(Op::Binary(op), line);
            }
        }
    }

    fn block(&mut self, body: &[Stmt]) -> Result<(), VmError> {
        for stmt in body {
            self.stmt(stmt)?;
        }
        Ok(())
    }

    fn stmt(&mut self, stmt: &Stmt) -> Result<(), VmError> {
        match stmt {
            Stmt::Assign(name, None, value, line) => {
                self.expr(value, *line);
                self.emit(Op::Store(name.clone()), *line);
            }
            Stmt::Assign(name, Some(index), value, line) => {
                self.expr(index, *line);
                self.expr(value, *line);
                self.emit(Op::StoreIndex(name.clone()), *line);
            }
            Stmt::Expr(expr, line) => {
                self.expr(expr, *line);
                self.emit(Op::Pop, *line);
            }
            Stmt::If(branches, otherwise, line) => {
                let mut ends = Vec::new();
                for (cond, body) in branches {
                    self.expr(cond, *line);
                    let skip = self.emit(Op::JumpIfFalse(0), *line);
                    self.block(body)?;
                    ends.push(self.emit(Op::Jump(0), *line));
                    let next = self.code.len();
                    self.patch(skip, next);
                }
                self.block(otherwise)?;
                let end = self.code.len();
                for at in ends {
                    self.patch(at, end);
                }
            }
            Stmt::While(cond, body, line) => {
                let top = self.code.len();
                self.expr(cond, *line);
                let exit = self.emit(Op::JumpIfFalse(0), *line);
                self.block(body)?;
                self.emit(Op::Jump(top), *line);
                let end = self.code.len();
                self.patch(exit, end);
            }
            Stmt::Return(value, line) => {
                match value {
                    Some(v) => self.expr(v, *line),
                    None => {
                        self.emit(Op::Push(Value::None), *line);
                    }
                }
                self.emit(Op::Return, *line);
            }
            Stmt::Join(handle, line) => {
                self.expr(handle, *line);
                self.emit(Op::Join, *line);
            }
            Stmt::Def(name, params, body) => {
                // Compiled out of line: jump over it.
                let skip = self.emit(Op::Jump(0), 0);
                let entry = self.code.len();
                self.functions.insert(
                    name.clone(),
                    Function {
                        params: params.clone(),
                        entry,
                    },
                );
                self.block(body)?;
                self.emit(Op::Push(Value::None), 0);
                self.emit(Op::Return, 0);
                let end = self.code.len();
                self.patch(skip, end);
            }
            Stmt::Thread(name, body) => {
                let skip = self.emit(Op::Jump(0), 0);
                self.threads.insert(name.clone(), self.code.len());
                self.block(body)?;
                self.emit(Op::Push(Value::None), 0);
                self.emit(Op::Return, 0);
                let end = self.code.len();
                self.patch(skip, end);
            }
        }
        Ok(())
    }
}

// ---- running ------------------------------------------------------------------------------

#[derive(Debug, Clone)]
struct Frame {
    return_to: usize,
    locals: BTreeMap<String, Value>,
}

#[derive(Debug, Clone)]
struct ThreadState {
    pc: usize,
    stack: Vec<Value>,
    frames: Vec<Frame>,
    done: bool,
    /// Waiting for this thread to end (`join`).
    joining: Option<usize>,
}

/// Instructions one thread may run in one cycle without ending it (a loop without `sync()`
/// would starve the real controller, which stops the program for it).
pub const INSTRUCTIONS_PER_CYCLE: usize = 200_000;

/// A loaded program.
#[derive(Debug, Clone)]
pub struct Program {
    compiled: Compiled,
    threads: Vec<ThreadState>,
    /// Variables of the main function, shared by its threads.
    globals: BTreeMap<String, Value>,
}

impl Program {
    /// Parses and compiles `text`; a file holding one `def` (as the controller receives our
    /// program) runs that function.
    pub fn load(text: &str) -> Result<Program, VmError> {
        let mut parser = Parser {
            tokens: lex(text)?,
            at: 0,
        };
        let statements = parser.block(&[])?;
        let mut compiled = Compiled::default();
        compiled.block(&statements)?;
        // Top-level code first, then the program's function when the file is one `def`.
        if let [Stmt::Def(name, params, _)] = statements.as_slice() {
            if !params.is_empty() {
                return Err(VmError::at(1, "the program's function takes no parameters"));
            }
            compiled.emit(Op::Call(name.clone(), 0), 1);
            compiled.emit(Op::Pop, 1);
        }
        compiled.emit(Op::Push(Value::None), 0);
        compiled.emit(Op::Return, 0);
        check_calls(&compiled)?;
        Ok(Program {
            compiled,
            threads: vec![ThreadState {
                pc: 0,
                stack: Vec::new(),
                frames: Vec::new(),
                done: false,
                joining: None,
            }],
            globals: BTreeMap::new(),
        })
    }

    /// The program has ended (its main thread returned).
    pub fn finished(&self) -> bool {
        self.threads[0].done
    }

    /// A variable of the program (for tests and the emulator's diagnostics).
    pub fn variable(&self, name: &str) -> Option<&Value> {
        self.globals.get(name).or_else(|| {
            self.threads[0]
                .frames
                .first()
                .and_then(|f| f.locals.get(name))
        })
    }

    /// Runs one controller cycle: every live thread until it ends its cycle or finishes.
    pub fn cycle(&mut self, controller: &mut dyn ScriptHost) -> Result<(), VmError> {
        for t in 0..self.threads.len() {
            if self.threads[t].done {
                continue;
            }
            if let Some(other) = self.threads[t].joining {
                if !self.threads[other].done {
                    continue;
                }
                self.threads[t].joining = None;
            }
            self.run_thread(t, controller)?;
        }
        Ok(())
    }

    fn run_thread(&mut self, t: usize, controller: &mut dyn ScriptHost) -> Result<(), VmError> {
        for _ in 0..INSTRUCTIONS_PER_CYCLE {
            let pc = self.threads[t].pc;
            let line = self.compiled.lines.get(pc).copied().unwrap_or(0);
            let op = self
                .compiled
                .code
                .get(pc)
                .cloned()
                .ok_or_else(|| VmError::at(line, "ran past the program's end"))?;
            self.threads[t].pc += 1;
            match self.step(t, op, line, controller)? {
                Step::Next => {}
                Step::EndOfCycle => return Ok(()),
                Step::Finished => {
                    self.threads[t].done = true;
                    return Ok(());
                }
            }
        }
        Err(VmError::at(
            self.compiled
                .lines
                .get(self.threads[t].pc)
                .copied()
                .unwrap_or(0),
            format!(
                "{INSTRUCTIONS_PER_CYCLE} instructions without ending the cycle (a loop without sync())"
            ),
        ))
    }

    fn pop(&mut self, t: usize, line: usize) -> Result<Value, VmError> {
        self.threads[t]
            .stack
            .pop()
            .ok_or_else(|| VmError::at(line, "internal: the stack is empty"))
    }

    fn load_var(&self, t: usize, name: &str, line: usize) -> Result<Value, VmError> {
        self.threads[t]
            .frames
            .last()
            .and_then(|f| f.locals.get(name))
            .or_else(|| self.globals.get(name))
            .cloned()
            .ok_or_else(|| VmError::at(line, format!("`{name}` is not defined")))
    }

    fn store_var(&mut self, t: usize, name: &str, value: Value) {
        // The main function's variables are the program's, shared with its threads.
        let in_main = self.threads[t].frames.len() <= 1 && t == 0;
        let in_thread = t > 0 && self.threads[t].frames.is_empty();
        if in_main || in_thread || self.globals.contains_key(name) {
            self.globals.insert(name.to_owned(), value);
        } else if let Some(frame) = self.threads[t].frames.last_mut() {
            frame.locals.insert(name.to_owned(), value);
        }
    }

    fn step(
        &mut self,
        t: usize,
        op: Op,
        line: usize,
        controller: &mut dyn ScriptHost,
    ) -> Result<Step, VmError> {
        match op {
            Op::Push(v) => self.threads[t].stack.push(v),
            Op::Load(name) => {
                let v = self.load_var(t, &name, line)?;
                self.threads[t].stack.push(v);
            }
            Op::Store(name) => {
                let v = self.pop(t, line)?;
                self.store_var(t, &name, v);
            }
            Op::StoreIndex(name) => {
                let value = self.pop(t, line)?;
                let index = self.pop(t, line)?;
                let mut list = self.load_var(t, &name, line)?;
                let i = index_of(&index, &list, line)?;
                if let Value::List(items) = &mut list {
                    items[i] = value;
                }
                self.store_var(t, &name, list);
            }
            Op::Index => {
                let index = self.pop(t, line)?;
                let list = self.pop(t, line)?;
                let i = index_of(&index, &list, line)?;
                let Value::List(items) = list else {
                    return Err(VmError::at(line, "only lists can be indexed"));
                };
                self.threads[t].stack.push(items[i].clone());
            }
            Op::MakeList(n) => {
                let at = self.threads[t]
                    .stack
                    .len()
                    .checked_sub(n)
                    .ok_or_else(|| VmError::at(line, "internal: short stack"))?;
                let items = self.threads[t].stack.split_off(at);
                self.threads[t].stack.push(Value::List(items));
            }
            Op::Not => {
                let v = self.pop(t, line)?.truthy(line)?;
                self.threads[t].stack.push(Value::Bool(!v));
            }
            Op::Neg => {
                let v = match self.pop(t, line)? {
                    Value::Int(i) => Value::Int(-i),
                    Value::Float(f) => Value::Float(-f),
                    other => return Err(VmError::at(line, format!("cannot negate {other:?}"))),
                };
                self.threads[t].stack.push(v);
            }
            Op::Binary(op) => {
                let right = self.pop(t, line)?;
                let left = self.pop(t, line)?;
                let v = binary(op, &left, &right, line)?;
                self.threads[t].stack.push(v);
            }
            Op::JumpIfFalseKeep(target) => {
                let top = self.threads[t].stack.last().cloned().unwrap_or(Value::None);
                if !top.truthy(line)? {
                    self.threads[t].pc = target;
                }
            }
            Op::JumpIfTrueKeep(target) => {
                let top = self.threads[t].stack.last().cloned().unwrap_or(Value::None);
                if top.truthy(line)? {
                    self.threads[t].pc = target;
                }
            }
            Op::Jump(target) => self.threads[t].pc = target,
            Op::JumpIfFalse(target) => {
                if !self.pop(t, line)?.truthy(line)? {
                    self.threads[t].pc = target;
                }
            }
            Op::Pop => {
                self.pop(t, line)?;
            }
            Op::Return => {
                let value = self.pop(t, line)?;
                match self.threads[t].frames.pop() {
                    Some(frame) => {
                        self.threads[t].pc = frame.return_to;
                        self.threads[t].stack.push(value);
                    }
                    None => return Ok(Step::Finished),
                }
            }
            Op::Run(name) => {
                let entry = *self
                    .compiled
                    .threads
                    .get(&name)
                    .ok_or_else(|| VmError::at(line, format!("no thread `{name}`")))?;
                self.threads.push(ThreadState {
                    pc: entry,
                    stack: Vec::new(),
                    frames: Vec::new(),
                    done: false,
                    joining: None,
                });
                let handle = Value::Thread(self.threads.len() - 1);
                self.threads[t].stack.push(handle);
            }
            Op::Join => match self.pop(t, line)? {
                Value::Thread(other) => {
                    if !self.threads.get(other).is_none_or(|s| s.done) {
                        self.threads[t].joining = Some(other);
                        return Ok(Step::EndOfCycle);
                    }
                }
                other => return Err(VmError::at(line, format!("cannot join {other:?}"))),
            },
            Op::Call(name, argc) => {
                let at = self.threads[t]
                    .stack
                    .len()
                    .checked_sub(argc)
                    .ok_or_else(|| VmError::at(line, "internal: short stack"))?;
                let args = self.threads[t].stack.split_off(at);
                if let Some(function) = self.compiled.functions.get(&name).cloned() {
                    if function.params.len() != argc {
                        return Err(VmError::at(
                            line,
                            format!(
                                "`{name}` takes {} arguments, not {argc}",
                                function.params.len()
                            ),
                        ));
                    }
                    let return_to = self.threads[t].pc;
                    self.threads[t].frames.push(Frame {
                        return_to,
                        locals: function.params.into_iter().zip(args).collect(),
                    });
                    self.threads[t].pc = function.entry;
                    return Ok(Step::Next);
                }
                if let Some(value) = builtin(&name, &args, line)? {
                    self.threads[t].stack.push(value);
                    return Ok(Step::Next);
                }
                match controller.call(&name, &args) {
                    Ok(Called::Value(v)) => self.threads[t].stack.push(v),
                    Ok(Called::EndOfCycle(v)) => {
                        self.threads[t].stack.push(v);
                        return Ok(Step::EndOfCycle);
                    }
                    Ok(Called::Blocked) => {
                        self.threads[t].stack.extend(args);
                        self.threads[t].pc -= 1;
                        return Ok(Step::EndOfCycle);
                    }
                    Err(message) => return Err(VmError::at(line, message)),
                }
            }
        }
        Ok(Step::Next)
    }
}

enum Step {
    Next,
    EndOfCycle,
    Finished,
}

fn index_of(index: &Value, list: &Value, line: usize) -> Result<usize, VmError> {
    let Value::List(items) = list else {
        return Err(VmError::at(line, "only lists can be indexed"));
    };
    let i = index
        .as_i64()
        .ok_or_else(|| VmError::at(line, format!("index {index:?} is not an integer")))?;
    usize::try_from(i)
        .ok()
        .filter(|i| *i < items.len())
        .ok_or_else(|| {
            VmError::at(
                line,
                format!("index {i} is outside the list of {}", items.len()),
            )
        })
}

fn binary(op: &str, left: &Value, right: &Value, line: usize) -> Result<Value, VmError> {
    if let (Value::Int(a), Value::Int(b)) = (left, right) {
        let (a, b) = (*a, *b);
        return Ok(match op {
            "+" => Value::Int(a.wrapping_add(b)),
            "-" => Value::Int(a.wrapping_sub(b)),
            "*" => Value::Int(a.wrapping_mul(b)),
            "/" if b == 0 => return Err(VmError::at(line, "division by zero")),
            "/" => Value::Float(a as f64 / b as f64),
            "%" if b == 0 => return Err(VmError::at(line, "division by zero")),
            "%" => Value::Int(a.rem_euclid(b)),
            "==" => Value::Bool(a == b),
            "!=" => Value::Bool(a != b),
            "<" => Value::Bool(a < b),
            ">" => Value::Bool(a > b),
            "<=" => Value::Bool(a <= b),
            ">=" => Value::Bool(a >= b),
            _ => return Err(VmError::at(line, format!("unknown operator {op}"))),
        });
    }
    if matches!(op, "==" | "!=") {
        let equal = match (left.as_f64(), right.as_f64()) {
            (Some(a), Some(b))
                if !matches!(left, Value::Bool(_)) || !matches!(right, Value::Bool(_)) =>
            {
                a == b
            }
            _ => left == right,
        };
        return Ok(Value::Bool(if op == "==" { equal } else { !equal }));
    }
    let (Some(a), Some(b)) = (left.as_f64(), right.as_f64()) else {
        return Err(VmError::at(
            line,
            format!("{op} needs numbers, not {left:?} and {right:?}"),
        ));
    };
    Ok(match op {
        "+" => Value::Float(a + b),
        "-" => Value::Float(a - b),
        "*" => Value::Float(a * b),
        "/" => Value::Float(a / b),
        "%" => Value::Float(a % b),
        // IEEE comparisons: anything with NaN is false.
        "<" => Value::Bool(a < b),
        ">" => Value::Bool(a > b),
        "<=" => Value::Bool(a <= b),
        ">=" => Value::Bool(a >= b),
        _ => return Err(VmError::at(line, format!("unknown operator {op}"))),
    })
}

/// Pure builtins the VM evaluates itself; `None`: not one of them.
fn builtin(name: &str, args: &[Value], line: usize) -> Result<Option<Value>, VmError> {
    let number = |i: usize| -> Result<f64, VmError> {
        args.get(i).and_then(Value::as_f64).ok_or_else(|| {
            VmError::at(
                line,
                format!("{name}() needs a number as argument {}", i + 1),
            )
        })
    };
    Ok(Some(match name {
        "norm" => match args.first() {
            Some(Value::List(_)) => {
                let v = args[0]
                    .as_vector()
                    .ok_or_else(|| VmError::at(line, "norm() of a list of non-numbers"))?;
                Value::Float(v.iter().map(|x| x * x).sum::<f64>().sqrt())
            }
            _ => Value::Float(number(0)?.abs()),
        },
        "sqrt" => Value::Float(number(0)?.sqrt()),
        "floor" => Value::Int(number(0)?.floor() as i64),
        "fabs" => Value::Float(number(0)?.abs()),
        _ => return Ok(None),
    }))
}

/// Every call names a function of the program, a pure builtin or one the emulator implements.
fn check_calls(compiled: &Compiled) -> Result<(), VmError> {
    for (op, line) in compiled.code.iter().zip(&compiled.lines) {
        if let Op::Call(name, _) = op
            && !compiled.functions.contains_key(name)
            && !matches!(name.as_str(), "norm" | "sqrt" | "floor" | "fabs")
            && !CONTROLLER_BUILTINS.contains(&name.as_str())
        {
            return Err(VmError::at(
                *line,
                format!("`{name}()` is outside the emulator's URScript subset"),
            ));
        }
    }
    Ok(())
}

/// The controller functions the emulator implements.
pub const CONTROLLER_BUILTINS: [&str; 12] = [
    "read_input_integer_register",
    "read_input_float_register",
    "write_output_integer_register",
    "write_output_float_register",
    "set_tool_digital_out",
    "get_target_joint_positions",
    "get_actual_joint_positions",
    "servoj",
    "stopj",
    "sync",
    "rtde_set_watchdog",
    "textmsg",
];

#[cfg(test)]
mod tests {
    use super::*;

    /// A controller that records calls and serves registers.
    #[derive(Default)]
    struct Fake {
        ints: BTreeMap<i64, i64>,
        floats: BTreeMap<i64, f64>,
        out_ints: BTreeMap<i64, i64>,
        calls: Vec<String>,
        joints: Vec<f64>,
    }

    impl ScriptHost for Fake {
        fn call(&mut self, name: &str, args: &[Value]) -> Result<Called, String> {
            self.calls.push(name.to_owned());
            let n = || args.first().and_then(Value::as_i64).unwrap_or(-1);
            Ok(match name {
                "read_input_integer_register" => {
                    Called::Value(Value::Int(*self.ints.get(&n()).unwrap_or(&0)))
                }
                "read_input_float_register" => {
                    Called::Value(Value::Float(*self.floats.get(&n()).unwrap_or(&0.0)))
                }
                "write_output_integer_register" => {
                    self.out_ints.insert(n(), args[1].as_i64().unwrap_or(0));
                    Called::Value(Value::None)
                }
                "get_target_joint_positions" => Called::Value(Value::List(
                    self.joints.iter().map(|j| Value::Float(*j)).collect(),
                )),
                "servoj" => {
                    self.joints = args[0].as_vector().unwrap_or_default();
                    Called::EndOfCycle(Value::None)
                }
                "stopj" | "sync" => Called::EndOfCycle(Value::None),
                _ => Called::Value(Value::None),
            })
        }
    }

    #[test]
    fn arithmetic_lists_and_control_flow() {
        let program = "def p():\n  x = 0\n  q = [1, 2.5, -3]\n  i = 0\n  while i < 3:\n    x = x + q[i] * 2\n    i = i + 1\n  end\n  if x > 1 and not False:\n    y = 1\n  elif x > 0:\n    y = 2\n  else:\n    y = 3\n  end\n  q[1] = norm(-4)\nend\n";
        let mut vm = Program::load(program).unwrap();
        vm.cycle(&mut Fake::default()).unwrap();
        assert!(vm.finished());
        assert_eq!(vm.variable("x"), Some(&Value::Float(1.0)));
        assert_eq!(vm.variable("y"), Some(&Value::Int(2)));
        assert_eq!(
            vm.variable("q"),
            Some(&Value::List(vec![
                Value::Int(1),
                Value::Float(4.0),
                Value::Int(-3)
            ]))
        );
    }

    #[test]
    fn nan_is_only_unequal_to_itself() {
        let program = "def p():\n  x = sqrt(-1)\n  a = x != x\n  b = x > 0 or x <= 0\nend\n";
        let mut vm = Program::load(program).unwrap();
        vm.cycle(&mut Fake::default()).unwrap();
        assert_eq!(vm.variable("a"), Some(&Value::Bool(true)));
        assert_eq!(vm.variable("b"), Some(&Value::Bool(false)));
    }

    #[test]
    fn sync_suspends_inside_nested_loops_and_threads_share_variables() {
        let program = "def p():\n  n = 0\n  thread counter():\n    while True:\n      n = n + 1\n      sync()\n    end\n  end\n  t = run counter()\n  while n < 3:\n    sync()\n  end\n  done = True\nend\n";
        let mut vm = Program::load(program).unwrap();
        let mut fake = Fake::default();
        for _ in 0..2 {
            vm.cycle(&mut fake).unwrap();
            assert!(!vm.finished());
        }
        for _ in 0..3 {
            vm.cycle(&mut fake).unwrap();
        }
        assert!(vm.finished());
        assert_eq!(vm.variable("done"), Some(&Value::Bool(true)));
    }

    #[test]
    fn outside_the_subset_is_a_clear_error_at_load_time() {
        let err = Program::load("def p():\n  movel([0,0,0,0,0,0])\nend\n").unwrap_err();
        assert_eq!(err.line, 2);
        assert!(err.message.contains("movel"), "{err}");
        let err = Program::load("def p():\n  global x = 1\nend\n").unwrap_err();
        assert!(err.message.contains("global"), "{err}");
        let err = Program::load("def p():\n  if True:\n    x = 1\nend\n").unwrap_err();
        assert!(err.message.contains("end"), "{err}");
    }

    #[test]
    fn a_loop_without_sync_is_stopped() {
        let mut vm = Program::load("def p():\n  while True:\n    x = 1\n  end\nend\n").unwrap();
        let err = vm.cycle(&mut Fake::default()).unwrap_err();
        assert!(err.message.contains("sync"), "{err}");
    }

    #[test]
    fn our_servo_program_runs_stops_on_a_stalled_heartbeat_and_refuses_nan() {
        let parameters = crate::urscript::ServoParameters::default();
        let text = crate::urscript::render(&parameters).unwrap();
        let mut vm = Program::load(&text).unwrap();
        let mut fake = Fake {
            joints: vec![0.0, -1.57, 1.2, -1.2, -1.57, 0.3],
            ..Fake::default()
        };
        // Armed by a fresh heartbeat and a Hold.
        for beat in 1..=2 {
            fake.ints.insert(24, beat);
            vm.cycle(&mut fake).unwrap();
        }
        assert_eq!(fake.out_ints.get(&25), Some(&0), "armed, holding");
        // Servo with a fresh heartbeat and target counter every cycle: targets are followed.
        fake.ints.insert(25, 1);
        for beat in 3..=7 {
            fake.ints.insert(24, beat);
            fake.ints.insert(27, beat);
            for (i, q) in [0.0, -1.57, 1.2, -1.2, -1.57, 0.3 + 0.001 * beat as f64]
                .iter()
                .enumerate()
            {
                fake.floats.insert(24 + i as i64, *q);
            }
            vm.cycle(&mut fake).unwrap();
        }
        assert_eq!(fake.out_ints.get(&25), Some(&1), "servoing");
        assert_eq!(fake.out_ints.get(&24), Some(&7), "the heartbeat is echoed");
        assert!((fake.joints[5] - 0.307).abs() < 1e-12, "{:?}", fake.joints);
        // The heartbeat stalls: after the watchdog's cycles the program stops and latches.
        for _ in 0..parameters.watchdog_cycles + 3 {
            vm.cycle(&mut fake).unwrap();
        }
        assert_eq!(fake.out_ints.get(&25), Some(&2), "watchdog stop");
        assert!(fake.calls.iter().any(|c| c == "stopj"));
        // An acknowledge clears the latch; a NaN target is refused and latched.
        fake.ints.insert(25, 2);
        fake.ints.insert(24, 100);
        vm.cycle(&mut fake).unwrap();
        assert_eq!(fake.out_ints.get(&25), Some(&0));
        fake.ints.insert(25, 1);
        fake.floats.insert(26, f64::NAN);
        fake.ints.insert(24, 101);
        fake.ints.insert(27, 101);
        vm.cycle(&mut fake).unwrap();
        assert_eq!(fake.out_ints.get(&25), Some(&3), "a NaN target is rejected");
    }
}
