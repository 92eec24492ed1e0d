"""URScript source to an abstract syntax tree: the mock controller's tokenizer and parser.

The language as real programs use it (UR's script manual, and the programs that
ur_rtde, the UR client library and this project send): ``def``/``thread`` blocks closed
by ``end``, ``if``/``elif``/``else``, ``while``, ``break``/``continue``/``return``,
``global``/``local`` declarations, ``run``/``join``/``kill``, ``enter_critical`` /
``exit_critical``, numbers, booleans, strings, lists ``[...]`` and poses ``p[...]``
with indexing and element assignment, arithmetic, comparison and ``and``/``or``/
``xor``/``not``, calls with positional and named arguments.

Blocks are closed by ``end``, so indentation means nothing and the grammar is
free-form: a line break ends an expression that is complete, and is skipped where an
operand must follow (after an operator or ``=``), as the controller accepts it (ur_rtde
injects its register offsets on the line after ``global reg_offset_float =``).

A malformed program raises :class:`URScriptSyntaxError` with the line, as the
controller's ``Syntax error on line N`` does; nothing of such a program runs.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from vscbf_service.errors import VscbfError

#: the longest program the parser accepts [characters] (ur_rtde's is about 45 000)
MAX_PROGRAM_CHARS = 2_000_000
#: the deepest nesting of blocks and expressions the parser follows
MAX_NESTING = 200

KEYWORDS = frozenset(
    {
        "def", "sec", "thread", "end", "if", "elif", "else", "while", "return", "break",
        "continue", "global", "local", "run", "join", "kill", "True", "False", "and", "or",
        "xor", "not", "enter_critical", "exit_critical", "halt", "pass",
    }
)


class URScriptError(VscbfError):
    """A URScript program is wrong: at compile time or when it runs."""

    def __init__(self, message: str, line: int = 0):
        self.message = message
        self.line = line
        super().__init__(f"line {line}: {message}" if line else message)


class URScriptSyntaxError(URScriptError):
    """The program does not parse, or names something that does not exist (compile error)."""


# --------------------------------------------------------------------------- tokens


@dataclass(frozen=True)
class Token:
    """One token: ``kind`` is NUM, STR, NAME, KW, OP, NL or EOF."""

    kind: str
    text: str
    line: int
    value: object = None


_TOKEN_RE = re.compile(
    r"""
    (?P<ws>[ \t\r\f\v]+|\\\r?\n)
  | (?P<comment>\#[^\n]*)
  | (?P<nl>\n)
  | (?P<num>(?:\d+\.\d*|\.\d+|\d+)(?:[eE][+-]?\d+)?)
  | (?P<str>"(?:[^"\\\n]|\\.)*"|'(?:[^'\\\n]|\\.)*')
  | (?P<name>[A-Za-z_][A-Za-z0-9_]*)
  | (?P<op>==|!=|<=|>=|[-+*/%<>=(),\[\]:{}.;])
    """,
    re.VERBOSE,
)
_ESCAPES = {"n": "\n", "t": "\t", "\\": "\\", '"': '"', "'": "'", "r": "\r"}


def tokenize(text: str) -> list[Token]:
    """Cut ``text`` into tokens; raise URScriptSyntaxError on a character that starts none."""
    if len(text) > MAX_PROGRAM_CHARS:
        raise URScriptSyntaxError(f"program too long: {len(text)} characters (limit {MAX_PROGRAM_CHARS})")
    tokens: list[Token] = []
    line, pos, depth = 1, 0, 0
    n = len(text)
    while pos < n:
        m = _TOKEN_RE.match(text, pos)
        if m is None:
            raise URScriptSyntaxError(f"unexpected character {text[pos]!r}", line)
        kind = m.lastgroup
        s = m.group()
        pos = m.end()
        if kind == "ws":
            line += s.count("\n")
        elif kind == "comment":
            pass
        elif kind == "nl":
            if depth == 0 and tokens and tokens[-1].kind != "NL":
                tokens.append(Token("NL", "\n", line))
            line += 1
        elif kind == "num":
            value: object = float(s) if any(c in s for c in ".eE") else int(s)
            tokens.append(Token("NUM", s, line, value))
        elif kind == "str":
            body = re.sub(r"\\(.)", lambda e: _ESCAPES.get(e.group(1), e.group(1)), s[1:-1])
            tokens.append(Token("STR", s, line, body))
        elif kind == "name":
            tokens.append(Token("KW" if s in KEYWORDS else "NAME", s, line))
        else:
            if s in "([{":
                depth += 1
            elif s in ")]}":
                depth = max(0, depth - 1)
            tokens.append(Token("OP", s, line))
    tokens.append(Token("EOF", "", line))
    return tokens


# --------------------------------------------------------------------------- the tree


@dataclass
class Node:
    """A node of the tree; ``line`` is where it starts."""

    line: int


@dataclass
class Const(Node):
    """A literal number, boolean or string."""

    value: object


@dataclass
class Name(Node):
    """A variable or function name."""

    id: str


@dataclass
class ListLit(Node):
    """``[a, b, ...]``."""

    items: list[Node]


@dataclass
class PoseLit(Node):
    """``p[x, y, z, rx, ry, rz]``."""

    items: list[Node]


@dataclass
class Index(Node):
    """``target[index]``."""

    target: Node
    index: Node


@dataclass
class Unary(Node):
    """``-x`` or ``not x``."""

    op: str
    operand: Node


@dataclass
class Binary(Node):
    """``left op right`` (arithmetic, comparison, ``and``/``or``/``xor``)."""

    op: str
    left: Node
    right: Node


@dataclass
class Call(Node):
    """``name(args, key=value, ...)``."""

    name: str
    args: list[Node]
    kwargs: list[tuple[str, Node]]


@dataclass
class Run(Node):
    """``run thread_name()``: start a thread, its handle is the value."""

    name: str


@dataclass
class Assign(Node):
    """``target = value``; ``scope`` is '' (free), 'global' or 'local'."""

    target: Node
    value: Node | None
    scope: str = ""


@dataclass
class ExprStmt(Node):
    """A call (or ``run``) whose value is dropped."""

    expr: Node


@dataclass
class If(Node):
    """``if``/``elif``/``else``: (condition, body) pairs and the else body."""

    branches: list[tuple[Node, list[Node]]]
    orelse: list[Node]


@dataclass
class While(Node):
    """``while cond: ... end``."""

    cond: Node
    body: list[Node]


@dataclass
class Return(Node):
    """``return [value]``."""

    value: Node | None


@dataclass
class Simple(Node):
    """``break``, ``continue``, ``enter_critical``, ``exit_critical``, ``halt``, ``pass``."""

    word: str


@dataclass
class ThreadOp(Node):
    """``kill handle`` or ``join handle``."""

    op: str
    handle: Node


@dataclass
class FunctionDef(Node):
    """``def name(params): ... end`` or ``thread name(): ... end``."""

    name: str
    params: list[str]
    defaults: list[Node | None]
    body: list[Node]
    is_thread: bool = False
    #: names assigned in the body without a qualifier, and the qualified ones
    assigned: set[str] = field(default_factory=set)
    declared_global: set[str] = field(default_factory=set)
    declared_local: set[str] = field(default_factory=set)


@dataclass
class Program:
    """A whole program: its name, top-level statements and every function and thread."""

    name: str
    body: list[Node]
    functions: dict[str, FunctionDef]
    #: variables of the program's own scope (assigned at program level or declared global)
    globals: set[str]
    secondary: bool = False


# --------------------------------------------------------------------------- the parser


_COMPARE = ("==", "!=", "<", ">", "<=", ">=")


class _Parser:
    def __init__(self, tokens: list[Token]):
        self.tokens = tokens
        self.i = 0
        self.depth = 0
        self.functions: dict[str, FunctionDef] = {}
        self.scopes: list[FunctionDef | None] = [None]  # None: program level
        self.program_assigned: set[str] = set()
        self.declared_global: set[str] = set()
        self._loops = 0

    # ---- token helpers
    @property
    def tok(self) -> Token:
        return self.tokens[self.i]

    def advance(self) -> Token:
        t = self.tokens[self.i]
        if t.kind != "EOF":
            self.i += 1
        return t

    def at(self, kind: str, text: str | None = None) -> bool:
        t = self.tokens[self.i]
        return t.kind == kind and (text is None or t.text == text)

    def at_op(self, text: str) -> bool:
        return self.at("OP", text)

    def at_kw(self, text: str) -> bool:
        return self.at("KW", text)

    def expect_op(self, text: str, what: str) -> Token:
        if not self.at_op(text):
            self.fail(f"expected {text!r} {what}")
        return self.advance()

    def expect_name(self, what: str) -> Token:
        if not self.at("NAME"):
            self.fail(f"expected a name {what}")
        return self.advance()

    def skip_nl(self) -> None:
        while self.tok.kind == "NL":
            self.i += 1

    def fail(self, message: str) -> None:
        t = self.tok
        found = "end of program" if t.kind == "EOF" else "line break" if t.kind == "NL" else repr(t.text)
        raise URScriptSyntaxError(f"{message}, found {found}", t.line)

    def nest(self) -> None:
        self.depth += 1
        if self.depth > MAX_NESTING:
            raise URScriptSyntaxError(f"nesting deeper than {MAX_NESTING}", self.tok.line)

    # ---- program
    def program(self) -> Program:
        self.skip_nl()
        name = "<script>"
        secondary = False
        start = self.i
        if self.at_kw("def") or self.at_kw("sec"):
            # one top-level def: that is the program; its body runs
            j = self._matching_end(self.i)
            if j is not None and all(t.kind in ("NL", "EOF") for t in self.tokens[j + 1 :]):
                secondary = self.tok.text == "sec"
                self.advance()
                name = self.expect_name("after def").text
                self.expect_op("(", "after the program name")
                self.expect_op(")", "(a program takes no parameters)")
                self.expect_op(":", "after the program's parameters")
                body = self.block(("end",))
                self.advance()  # end
                self.skip_nl()
                return self._finish(name, body, secondary)
            self.i = start
        body = self.block(())
        if not self.at("EOF"):
            self.fail("expected a statement")
        return self._finish(name, body, secondary)

    def _finish(self, name: str, body: list[Node], secondary: bool) -> Program:
        if not self.at("EOF"):
            self.fail("expected the end of the program")
        names = self.program_assigned | self.declared_global | set(self.functions)
        return Program(name, body, self.functions, names, secondary)

    def _matching_end(self, i: int) -> int | None:
        """Index of the ``end`` that closes the block opened at token ``i`` (a cheap scan)."""
        depth = 0
        opens = {"def", "sec", "thread", "if", "while"}
        for j in range(i, len(self.tokens)):
            t = self.tokens[j]
            if t.kind == "KW" and t.text in opens:
                depth += 1
            elif t.kind == "KW" and t.text == "end":
                depth -= 1
                if depth == 0:
                    return j
        return None

    def block(self, terminators: tuple[str, ...]) -> list[Node]:
        self.nest()
        body: list[Node] = []
        while True:
            self.skip_nl()
            t = self.tok
            if t.kind == "EOF":
                if terminators:
                    self.fail(f"expected {' or '.join(repr(w) for w in terminators)}")
                break
            if t.kind == "KW" and t.text in terminators:
                break
            stmt = self.statement()
            if stmt is not None:
                body.append(stmt)
            if not (self.tok.kind in ("NL", "EOF") or self.at_op(";") or self._starts_statement()):
                self.fail("expected a line break after the statement")
            if self.at_op(";"):
                self.advance()
        self.depth -= 1
        return body

    def _starts_statement(self) -> bool:
        t = self.tok
        if t.kind == "KW":
            return t.text not in ("and", "or", "xor", "not", "True", "False")
        return t.kind == "NAME"

    # ---- statements
    def statement(self) -> Node | None:
        t = self.tok
        if t.kind == "KW":
            word = t.text
            if word in ("def", "thread"):
                return self.function_def()
            if word == "if":
                return self.if_stmt()
            if word == "while":
                self.advance()
                cond = self.expr()
                self.expect_op(":", "after the while condition")
                self._loops += 1
                body = self.block(("end",))
                self._loops -= 1
                self.advance()
                return While(t.line, cond, body)
            if word == "return":
                self.advance()
                value = None
                if not (self.tok.kind in ("NL", "EOF") or self.at_kw("end") or self.at_kw("elif")
                        or self.at_kw("else")):
                    value = self.expr()
                return Return(t.line, value)
            if word in ("break", "continue", "enter_critical", "exit_critical", "halt", "pass"):
                self.advance()
                if word in ("break", "continue") and not self._in_loop():
                    raise URScriptSyntaxError(f"'{word}' outside a loop", t.line)
                return Simple(t.line, word)
            if word in ("global", "local"):
                self.advance()
                name = self.expect_name(f"after {word}").text
                scope = self.scopes[-1]
                if word == "global":
                    self.declared_global.add(name)
                    if scope is not None:
                        scope.declared_global.add(name)
                elif scope is not None:
                    scope.declared_local.add(name)
                value = None
                if self.at_op("="):
                    self.advance()
                    self.skip_nl()
                    value = self.expr()
                return Assign(t.line, Name(t.line, name), value, word)
            if word in ("kill", "join"):
                self.advance()
                return ThreadOp(t.line, word, self.expr())
            if word == "run":
                return ExprStmt(t.line, self.expr())
            if word in ("end", "elif", "else"):
                self.fail("unexpected")
            self.fail("expected a statement")
        if t.kind == "NAME":
            expr = self.expr()
            if self.at_op("="):
                if not isinstance(expr, Name | Index):
                    self.fail("cannot assign to this expression")
                self.advance()
                self.skip_nl()
                value = self.expr()
                root = expr
                while isinstance(root, Index):
                    root = root.target
                if isinstance(root, Name):
                    self._note_assigned(root.id)
                return Assign(t.line, expr, value)
            if not isinstance(expr, Call | Run):
                raise URScriptSyntaxError("a statement must be a call or an assignment", t.line)
            return ExprStmt(t.line, expr)
        self.fail("expected a statement")
        return None

    def _in_loop(self) -> bool:
        return self._loops > 0

    def _note_assigned(self, name: str) -> None:
        scope = self.scopes[-1]
        if scope is None:
            self.program_assigned.add(name)
        else:
            scope.assigned.add(name)

    def function_def(self) -> FunctionDef:
        t = self.advance()
        is_thread = t.text == "thread"
        name = self.expect_name(f"after {t.text}").text
        self.expect_op("(", f"after the {t.text} name")
        params: list[str] = []
        defaults: list[Node | None] = []
        while not self.at_op(")"):
            params.append(self.expect_name("as a parameter").text)
            if self.at_op("="):
                self.advance()
                defaults.append(self.expr())
            else:
                defaults.append(None)
            if not self.at_op(","):
                break
            self.advance()
        self.expect_op(")", "after the parameters")
        if is_thread and params:
            raise URScriptSyntaxError(f"thread {name} cannot take parameters", t.line)
        self.expect_op(":", "after the parameters")
        if name in self.functions:
            raise URScriptSyntaxError(f"{name} is defined twice", t.line)
        fn = FunctionDef(t.line, name, params, defaults, [], is_thread)
        self.functions[name] = fn
        self.scopes.append(fn)
        loops, self._loops = self._loops, 0
        fn.body = self.block(("end",))
        self._loops = loops
        self.scopes.pop()
        self.advance()
        return fn

    def if_stmt(self) -> If:
        t = self.advance()
        branches: list[tuple[Node, list[Node]]] = []
        cond = self.expr()
        self.expect_op(":", "after the if condition")
        branches.append((cond, self.block(("elif", "else", "end"))))
        orelse: list[Node] = []
        while True:
            if self.at_kw("elif"):
                self.advance()
                cond = self.expr()
                self.expect_op(":", "after the elif condition")
                branches.append((cond, self.block(("elif", "else", "end"))))
            elif self.at_kw("else"):
                self.advance()
                self.expect_op(":", "after else")
                orelse = self.block(("end",))
            else:
                break
        if not self.at_kw("end"):
            self.fail("expected 'end' closing the if")
        self.advance()
        return If(t.line, branches, orelse)

    # ---- expressions (lowest precedence first)
    def expr(self) -> Node:
        self.nest()
        node = self.or_expr()
        self.depth -= 1
        return node

    def _binary(self, ops: tuple[str, ...], sub: str, keyword: bool) -> Node:
        node = getattr(self, sub)()
        while (self.tok.kind == ("KW" if keyword else "OP")) and self.tok.text in ops:
            t = self.advance()
            self.skip_nl()
            node = Binary(t.line, t.text, node, getattr(self, sub)())
        return node

    def or_expr(self) -> Node:
        return self._binary(("or", "xor"), "and_expr", True)

    def and_expr(self) -> Node:
        return self._binary(("and",), "not_expr", True)

    def not_expr(self) -> Node:
        if self.at_kw("not"):
            t = self.advance()
            self.skip_nl()
            self.nest()
            node = Unary(t.line, "not", self.not_expr())
            self.depth -= 1
            return node
        return self.compare()

    def compare(self) -> Node:
        return self._binary(_COMPARE, "additive", False)

    def additive(self) -> Node:
        return self._binary(("+", "-"), "term", False)

    def term(self) -> Node:
        return self._binary(("*", "/", "%"), "unary", False)

    def unary(self) -> Node:
        if self.at_op("-") or self.at_op("+"):
            t = self.advance()
            self.skip_nl()
            self.nest()
            operand = self.unary()
            self.depth -= 1
            if t.text == "+":
                return operand
            if isinstance(operand, Const) and isinstance(operand.value, int | float) and not isinstance(
                operand.value, bool
            ):
                return Const(t.line, -operand.value)
            return Unary(t.line, "-", operand)
        return self.postfix()

    def postfix(self) -> Node:
        node = self.atom()
        while self.at_op("["):
            t = self.advance()
            index = self.expr()
            self.expect_op("]", "closing the index")
            node = Index(t.line, node, index)
        return node

    def _items(self, close: str) -> list[Node]:
        items: list[Node] = []
        while not self.at_op(close):
            items.append(self.expr())
            if not self.at_op(","):
                break
            self.advance()
        self.expect_op(close, "closing the list")
        return items

    def atom(self) -> Node:
        self.skip_nl()
        t = self.tok
        if t.kind == "NUM" or t.kind == "STR":
            self.advance()
            return Const(t.line, t.value)
        if t.kind == "KW" and t.text in ("True", "False"):
            self.advance()
            return Const(t.line, t.text == "True")
        if t.kind == "KW" and t.text == "run":
            self.advance()
            name = self.expect_name("after run").text
            self.expect_op("(", "after the thread name")
            self.expect_op(")", "(a thread takes no arguments)")
            return Run(t.line, name)
        if t.kind == "OP" and t.text == "(":
            self.advance()
            node = self.expr()
            self.expect_op(")", "closing the parenthesis")
            return node
        if t.kind == "OP" and t.text == "[":
            self.advance()
            return ListLit(t.line, self._items("]"))
        if t.kind == "NAME":
            self.advance()
            nxt = self.tok
            if t.text == "p" and nxt.kind == "OP" and nxt.text == "[" and self._adjacent(t, nxt):
                self.advance()
                items = self._items("]")
                if len(items) == 1:  # a variable named p, indexed
                    return Index(t.line, Name(t.line, "p"), items[0])
                if len(items) != 6:
                    raise URScriptSyntaxError(f"a pose has 6 values, got {len(items)}", t.line)
                return PoseLit(t.line, items)
            if nxt.kind == "OP" and nxt.text == "(":
                self.advance()
                args: list[Node] = []
                kwargs: list[tuple[str, Node]] = []
                while not self.at_op(")"):
                    after = self.tokens[min(self.i + 1, len(self.tokens) - 1)]  # EOF is last
                    if self.at("NAME") and after.kind == "OP" and after.text == "=":
                        key = self.advance().text
                        self.advance()
                        kwargs.append((key, self.expr()))
                    else:
                        if kwargs:
                            self.fail("a positional argument after a named one")
                        args.append(self.expr())
                    if not self.at_op(","):
                        break
                    self.advance()
                self.expect_op(")", "closing the arguments")
                return Call(t.line, t.text, args, kwargs)
            return Name(t.line, t.text)
        self.fail("expected a value")
        raise AssertionError  # unreachable

    def _adjacent(self, a: Token, b: Token) -> bool:
        # the tokenizer keeps no columns; p followed by '[' on the same line is a pose
        return a.line == b.line


def parse(text: str) -> Program:
    """Parse a whole program; raise URScriptSyntaxError with the line on any error."""
    try:
        return _Parser(tokenize(text)).program()
    except RecursionError as error:
        raise URScriptSyntaxError(f"nesting too deep ({error})") from error
