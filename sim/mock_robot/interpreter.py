"""The mock controller's URScript interpreter: compiled closures, cooperative threads.

A program's tree is compiled to closures; its threads run cooperatively, one
controller step at a time.

:func:`compile_program` resolves every name as the controller does (program-level
variables and ``global`` declarations are global; a free variable in a function is
the global of that name if there is one, else local; ``local`` forces local;
parameters are local) and turns the tree of :mod:`sim.mock_robot.urscript` into Python
closures. A name that is neither a variable, a function of the program nor a URScript
built-in is a compile error, as on the controller (``name 'x' is not defined``): the
program does not start. A URScript built-in that the mock does not implement stops the
program when it is called, with a runtime error that says so.

:class:`Interpreter` holds the running program. Every URScript thread (the program's
main body, and each ``run``) is a greenlet; :meth:`Interpreter.step` is one controller
step (2 ms, 8 ms on CB3): every runnable thread runs until it uses physical time
(``sync()``, ``sleep``, a motion function, ``join``) or ends, then the motion of the
step is commanded. Lists and poses are values: assigning or passing one copies it.
"""

from __future__ import annotations

import contextlib
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import greenlet

from sim.mock_robot import urscript as ast
from sim.mock_robot.urscript import URScriptError, URScriptSyntaxError


class Builtins(Protocol):
    """The built-in functions a program is compiled against (:mod:`sim.mock_robot.builtins`)."""

    def knows(self, name: str) -> bool:
        """Whether ``name`` is a URScript built-in (implemented or not)."""

    def lookup(self, name: str, line: int) -> Callable[..., Any]:
        """The callable for ``name``; raise URScriptSyntaxError if URScript has no such function."""

    def bind(self, interp: Interpreter) -> None:
        """Attach the interpreter whose threads the blocking functions suspend."""

_log = logging.getLogger(__name__)

#: loop iterations a thread may run in one step without using physical time
MAX_ITERATIONS_PER_STEP = 100_000
_RET = "\0return"


class Pose(list[float]):
    """A URScript pose ``p[x, y, z, rx, ry, rz]``: a list that knows it is a pose."""

    def __repr__(self) -> str:
        return "p" + super().__repr__()


class _Signal:
    __slots__ = ("name",)

    def __init__(self, name: str):
        self.name = name


BREAK, CONTINUE, RETURN = _Signal("break"), _Signal("continue"), _Signal("return")

Frame = dict[str, Any]
Expr = Callable[[Frame], Any]
Stmt = Callable[[Frame], "_Signal | None"]


def _copy(value: Any) -> Any:
    if type(value) is list:
        return [_copy(v) for v in value] if value and type(value[0]) is list else list(value)
    if type(value) is Pose:
        return Pose(value)
    return value


def to_str(value: Any) -> str:
    """URScript's text of a value (``textmsg``, ``to_str``)."""
    if isinstance(value, bool):
        return "True" if value else "False"
    if isinstance(value, float):
        return f"{value:.6g}" if value != int(value) or abs(value) >= 1e15 else f"{value:.1f}"
    if isinstance(value, Pose):
        return "p[" + ", ".join(to_str(v) for v in value) + "]"
    if isinstance(value, list):
        return "[" + ", ".join(to_str(v) for v in value) + "]"
    if isinstance(value, URThread):
        return f"<thread {value.name}>"
    return str(value)


# --------------------------------------------------------------------------- threads


@dataclass(eq=False)
class URThread:
    """One URScript thread: its greenlet, what it waits for, and its critical-section depth."""

    name: str
    body: Callable[[], None]
    glet: greenlet.greenlet | None = None
    wake_step: int = 0
    wait_for: Any = None  # a Motion, a URThread (join), or a popup marker
    finished: bool = False
    killed: bool = False
    critical: int = 0
    iterations: int = 0
    frame: Frame = field(default_factory=dict)


class ProgramStopped(Exception):  # noqa: N818 (a signal, not an error)
    """Raised inside a thread when the program is stopped (``halt``, an error): unwind."""


@dataclass
class _Scope:
    """How names resolve inside one function (or at program level when ``fn`` is None)."""

    fn: ast.FunctionDef | None
    locals: set[str]


class _Compiler:
    def __init__(self, program: ast.Program, builtins: Builtins):
        self.program = program
        self.builtins = builtins
        self.globals: dict[str, Any] = {}
        self.functions: dict[str, Callable[..., Any]] = {}
        self.threads: dict[str, Callable[[], None]] = {}
        self.interp: Interpreter | None = None

    # ---- names
    def scope_for(self, fn: ast.FunctionDef | None) -> _Scope:
        if fn is None:
            return _Scope(None, set())
        g = self.program.globals
        local = set(fn.params) | fn.declared_local | {n for n in fn.assigned if n not in g}
        local -= fn.declared_global - fn.declared_local
        return _Scope(fn, local)

    def known(self, name: str) -> bool:
        return (
            name in self.program.globals
            or name in self.program.functions
            or self.builtins.knows(name)
        )

    # ---- expressions
    def expr(self, node: ast.Node, scope: _Scope) -> Expr:
        method = getattr(self, "_e_" + type(node).__name__)
        return method(node, scope)

    def _e_Const(self, node: ast.Const, scope: _Scope) -> Expr:
        value = node.value
        return lambda f: value

    def _e_Name(self, node: ast.Name, scope: _Scope) -> Expr:
        name, line = node.id, node.line
        if name in scope.locals:
            def local(f: Frame) -> Any:
                try:
                    return f[name]
                except KeyError:
                    raise URScriptError(f"variable '{name}' is used before it is assigned", line) from None
            return local
        if name in self.program.globals:
            g = self.globals

            def glob(f: Frame) -> Any:
                try:
                    return g[name]
                except KeyError:
                    raise URScriptError(f"variable '{name}' is used before it is assigned", line) from None
            return glob
        if scope.fn is None and name not in self.program.functions:
            # program level: every assigned name is global; anything else is unknown
            pass
        raise URScriptSyntaxError(f"name '{name}' is not defined", line)

    def _e_ListLit(self, node: ast.ListLit, scope: _Scope) -> Expr:
        items = [self.expr(i, scope) for i in node.items]
        return lambda f: [_copy(i(f)) for i in items]

    def _e_PoseLit(self, node: ast.PoseLit, scope: _Scope) -> Expr:
        items = [self.expr(i, scope) for i in node.items]
        line = node.line

        def pose(f: Frame) -> Pose:
            values = [i(f) for i in items]
            if not all(isinstance(v, int | float) for v in values):
                raise URScriptError("a pose holds numbers only", line)
            return Pose(float(v) for v in values)
        return pose

    def _e_Index(self, node: ast.Index, scope: _Scope) -> Expr:
        target = self.expr(node.target, scope)
        index = self.expr(node.index, scope)
        line = node.line

        def get(f: Frame) -> Any:
            seq, i = target(f), index(f)
            if not isinstance(seq, list | str):
                raise URScriptError(f"cannot index a {type_name(seq)}", line)
            if not isinstance(i, int) or isinstance(i, bool):
                raise URScriptError(f"index must be an integer, got {to_str(i)}", line)
            if not 0 <= i < len(seq):
                raise URScriptError(f"index {i} out of range (length {len(seq)})", line)
            return seq[i]
        return get

    def _e_Unary(self, node: ast.Unary, scope: _Scope) -> Expr:
        operand = self.expr(node.operand, scope)
        line = node.line
        if node.op == "not":
            def not_(f: Frame) -> bool:
                v = operand(f)
                if not isinstance(v, bool | int):
                    raise URScriptError(f"'not' needs a boolean, got {type_name(v)}", line)
                return not v
            return not_

        def neg(f: Frame) -> Any:
            v = operand(f)
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise URScriptError(f"cannot negate a {type_name(v)}", line)
            return -v
        return neg

    def _e_Binary(self, node: ast.Binary, scope: _Scope) -> Expr:
        op, line = node.op, node.line
        if op in ("and", "or"):
            # a chain (``cmd == 24 or cmd == 11 or ...``) is one loop, not nested closures
            operands = [self.expr(n, scope) for n in _chain(node, op)]
            if op == "or":
                def any_of(f: Frame) -> bool:
                    # a loop: cheaper than any() of a generator
                    for operand in operands:  # noqa: SIM110
                        if operand(f):
                            return True
                    return False
                return any_of

            def all_of(f: Frame) -> bool:
                for operand in operands:  # noqa: SIM110
                    if not operand(f):
                        return False
                return True
            return all_of
        if op in ("==", "!=") and isinstance(node.right, ast.Const):
            # the common ``x == 11``: compare with the constant directly
            const = node.right.value
            left_only = self.expr(node.left, scope)
            if op == "==":
                return lambda f: left_only(f) == const
            return lambda f: left_only(f) != const
        left = self.expr(node.left, scope)
        right = self.expr(node.right, scope)
        if op == "xor":
            return lambda f: bool(left(f)) != bool(right(f))
        if op == "==":
            return lambda f: left(f) == right(f)
        if op == "!=":
            return lambda f: left(f) != right(f)
        fn = _ARITH[op]

        def arith(f: Frame) -> Any:
            a, b = left(f), right(f)
            try:
                if type(a) in _NUM and type(b) in _NUM:
                    return fn(a, b)
            except ZeroDivisionError:
                raise URScriptError("division by zero", line) from None
            raise URScriptError(f"operator '{op}' needs numbers, got {type_name(a)} and {type_name(b)}", line)
        return arith

    def _e_Call(self, node: ast.Call, scope: _Scope) -> Expr:
        name, line = node.name, node.line
        args = [self.expr(a, scope) for a in node.args]
        kwargs = [(k, self.expr(v, scope)) for k, v in node.kwargs]
        fdef = self.program.functions.get(name)
        if fdef is not None:
            if fdef.is_thread:
                raise URScriptSyntaxError(f"{name} is a thread: start it with 'run {name}()'", line)
            return self.user_call(fdef, args, kwargs, line)
        if name in self.program.globals and name not in self.program.functions:
            raise URScriptSyntaxError(f"'{name}' is a variable, not a function", line)
        builtin = self.builtins.lookup(name, line)
        n = len(args)
        if not kwargs:
            if n == 0:
                return lambda f: builtin()
            if n == 1:
                a0 = args[0]
                return lambda f: builtin(a0(f))
            if n == 2:
                a0, a1 = args
                return lambda f: builtin(a0(f), a1(f))
            return lambda f: builtin(*[a(f) for a in args])
        return lambda f: builtin(*[a(f) for a in args], **{k: v(f) for k, v in kwargs})

    def user_call(self, fdef: ast.FunctionDef, args: list[Expr], kwargs: list[tuple[str, Expr]],
                  line: int) -> Expr:
        params = fdef.params
        name = fdef.name
        if len(args) > len(params):
            raise URScriptSyntaxError(f"{name}() takes {len(params)} arguments, {len(args)} given", line)
        for k, _ in kwargs:
            if k not in params:
                raise URScriptSyntaxError(f"{name}() has no parameter '{k}'", line)
        functions = self.functions
        defaults = self.defaults_of(fdef)
        required = [p for p, d in zip(params, fdef.defaults, strict=True) if d is None]
        given = set(params[: len(args)]) | {k for k, _ in kwargs}
        missing = [p for p in required if p not in given]
        if missing:
            raise URScriptSyntaxError(f"{name}() is missing arguments: {', '.join(missing)}", line)
        positional = list(zip(params, args, strict=False))
        if not kwargs and len(args) == len(params):
            # the usual call: every parameter by position
            def call_positional(f: Frame) -> Any:
                frame: Frame = {p: _copy(a(f)) for p, a in positional}
                try:
                    functions[name](frame)
                except RecursionError:
                    raise URScriptError(f"recursion too deep in {name}()", line) from None
                return frame.get(_RET)
            return call_positional

        def call(f: Frame) -> Any:
            frame: Frame = {}
            for p, a in positional:
                frame[p] = _copy(a(f))
            for k, v in kwargs:
                frame[k] = _copy(v(f))
            if len(frame) < len(params):
                for p, d in defaults.items():
                    if p not in frame:
                        frame[p] = d(f)
            try:
                functions[name](frame)
            except RecursionError:
                raise URScriptError(f"recursion too deep in {name}()", line) from None
            return frame.get(_RET)
        return call

    def defaults_of(self, fdef: ast.FunctionDef) -> dict[str, Expr]:
        program_scope = _Scope(None, set())
        return {
            p: self.expr(d, program_scope)
            for p, d in zip(fdef.params, fdef.defaults, strict=True)
            if d is not None
        }

    def _e_Run(self, node: ast.Run, scope: _Scope) -> Expr:
        name, line = node.name, node.line
        fdef = self.program.functions.get(name)
        if fdef is None or not fdef.is_thread:
            raise URScriptSyntaxError(f"'{name}' is not a thread", line)
        threads = self.threads

        def run(f: Frame) -> URThread:
            assert self.interp is not None
            return self.interp.start_thread(name, threads[name])
        return run

    # ---- statements
    def block(self, nodes: list[ast.Node], scope: _Scope) -> Stmt:
        stmts = [self.stmt(n, scope) for n in nodes]
        if not stmts:
            return lambda f: None
        if len(stmts) == 1:
            return stmts[0]

        def run_block(f: Frame) -> _Signal | None:
            for s in stmts:
                r = s(f)
                if r is not None:
                    return r
            return None
        return run_block

    def stmt(self, node: ast.Node, scope: _Scope) -> Stmt:
        method = getattr(self, "_s_" + type(node).__name__)
        return method(node, scope)

    def _s_FunctionDef(self, node: ast.FunctionDef, scope: _Scope) -> Stmt:
        return lambda f: None  # compiled once, up front

    def _s_ExprStmt(self, node: ast.ExprStmt, scope: _Scope) -> Stmt:
        e = self.expr(node.expr, scope)

        def run(f: Frame) -> None:
            e(f)
        return run

    def _s_Assign(self, node: ast.Assign, scope: _Scope) -> Stmt:
        line = node.line
        if node.value is None:  # a bare declaration: 'global x' / 'local x'
            return lambda f: None
        value = self.expr(node.value, scope)
        target = node.target
        if isinstance(target, ast.Name):
            name = target.id
            is_local = name in scope.locals and node.scope != "global"
            if node.scope == "local":
                is_local = True
            if is_local:
                def set_local(f: Frame) -> None:
                    f[name] = _copy(value(f))
                return set_local
            g = self.globals

            def set_global(f: Frame) -> None:
                g[name] = _copy(value(f))
            return set_global
        assert isinstance(target, ast.Index)
        container = self.expr(target.target, scope)
        index = self.expr(target.index, scope)

        def set_item(f: Frame) -> None:
            seq, i, v = container(f), index(f), value(f)
            if not isinstance(seq, list):
                raise URScriptError(f"cannot assign into a {type_name(seq)}", line)
            if not isinstance(i, int) or isinstance(i, bool) or not 0 <= i < len(seq):
                raise URScriptError(f"index {to_str(i)} out of range (length {len(seq)})", line)
            if isinstance(seq, Pose) and not isinstance(v, int | float):
                raise URScriptError("a pose holds numbers only", line)
            seq[i] = float(v) if isinstance(seq, Pose) else _copy(v)
        return set_item

    def _s_If(self, node: ast.If, scope: _Scope) -> Stmt:
        branches = [(self.expr(c, scope), self.block(b, scope)) for c, b in node.branches]
        orelse = self.block(node.orelse, scope)
        if len(branches) == 1 and not node.orelse:
            (cond, body), = branches

            def if_(f: Frame) -> _Signal | None:
                if cond(f):
                    return body(f)
                return None
            return if_

        def if_chain(f: Frame) -> _Signal | None:
            for cond, body in branches:
                if cond(f):
                    return body(f)
            return orelse(f)
        return if_chain

    def _s_While(self, node: ast.While, scope: _Scope) -> Stmt:
        cond = self.expr(node.cond, scope)
        body = self.block(node.body, scope)
        line = node.line

        def while_(f: Frame) -> _Signal | None:
            interp = self.interp
            assert interp is not None
            while cond(f):
                th = interp.current
                th.iterations += 1
                if th.iterations > MAX_ITERATIONS_PER_STEP:
                    raise URScriptError(
                        f"thread {th.name} ran {MAX_ITERATIONS_PER_STEP} loop iterations in one step"
                        " without using physical time (an infinite loop without sync()?)",
                        line,
                    )
                r = body(f)
                if r is BREAK:
                    break
                if r is RETURN:
                    return r
            return None
        return while_

    def _s_Return(self, node: ast.Return, scope: _Scope) -> Stmt:
        if node.value is None:
            def ret_none(f: Frame) -> _Signal:
                f[_RET] = None
                return RETURN
            return ret_none
        value = self.expr(node.value, scope)

        def ret(f: Frame) -> _Signal:
            f[_RET] = value(f)
            return RETURN
        return ret

    def _s_Simple(self, node: ast.Simple, scope: _Scope) -> Stmt:
        word = node.word
        if word == "break":
            return lambda f: BREAK
        if word == "continue":
            return lambda f: CONTINUE
        if word == "pass":
            return lambda f: None
        line = node.line

        def simple(f: Frame) -> None:
            assert self.interp is not None
            if word == "enter_critical":
                self.interp.enter_critical()
            elif word == "exit_critical":
                self.interp.exit_critical()
            else:  # halt
                self.interp.halt(line)
        return simple

    def _s_ThreadOp(self, node: ast.ThreadOp, scope: _Scope) -> Stmt:
        handle = self.expr(node.handle, scope)
        op = node.op

        def thread_op(f: Frame) -> None:
            assert self.interp is not None
            h = handle(f)
            if op == "kill":
                self.interp.kill(h)
            else:
                self.interp.join(h)
        return thread_op

    # ---- the whole program
    def compile(self) -> tuple[Stmt, _Scope]:
        for name, fdef in self.program.functions.items():
            scope = self.scope_for(fdef)
            body = self.block(fdef.body, scope)
            if fdef.is_thread:
                self.threads[name] = self._thread_body(body)
            else:
                self.functions[name] = body
        top = _Scope(None, set())
        return self.block(self.program.body, top), top

    def _thread_body(self, body: Stmt) -> Callable[[], None]:
        def run() -> None:
            body({})
        return run


def _chain(node: ast.Node, op: str) -> list[ast.Node]:
    """The operands of a left-nested chain of one boolean operator, in order."""
    operands: list[ast.Node] = []
    while isinstance(node, ast.Binary) and node.op == op:
        operands.extend(reversed(_chain(node.right, op)))
        node = node.left
    operands.append(node)
    return operands[::-1]


def type_name(value: Any) -> str:
    """URScript's name of a value's type, for messages."""
    if isinstance(value, bool):
        return "bool"
    if isinstance(value, int):
        return "int"
    if isinstance(value, float):
        return "float"
    if isinstance(value, Pose):
        return "pose"
    if isinstance(value, list):
        return "list"
    if isinstance(value, str):
        return "string"
    if isinstance(value, URThread):
        return "thread"
    return "none" if value is None else type(value).__name__


_NUM = (int, float, bool)
_ARITH: dict[str, Callable[[Any, Any], Any]] = {
    "+": lambda a, b: a + b,
    "-": lambda a, b: a - b,
    "*": lambda a, b: a * b,
    "/": lambda a, b: a / b,
    "%": lambda a, b: a % b,
    "<": lambda a, b: a < b,
    ">": lambda a, b: a > b,
    "<=": lambda a, b: a <= b,
    ">=": lambda a, b: a >= b,
}


# --------------------------------------------------------------------------- the running program


class Interpreter:
    """A compiled program and its threads; :meth:`step` runs one controller step.

    Raises URScriptSyntaxError from the constructor when the program does not compile.
    ``on_finish(error)`` is called once when the program ends: ``None`` when its main
    thread finished (or ``halt``), else the runtime error.
    """

    def __init__(self, program: ast.Program, builtins: Builtins,
                 on_finish: Callable[[URScriptError | None], None]):
        self.program = program
        self.name = program.name
        self.builtins = builtins
        self._compiler = _Compiler(program, builtins)
        main, _ = self._compiler.compile()
        self._compiler.interp = self
        self.globals = self._compiler.globals
        self.on_finish = on_finish
        self.step_no = 0
        self.threads: list[URThread] = []
        self.current = URThread("main", lambda: None)
        self.finished = False
        self.error: URScriptError | None = None
        self._sched: greenlet.greenlet | None = None
        self._critical_owner: URThread | None = None
        self._killed: list[URThread] = []
        self._main = self.start_thread(program.name, lambda: self._run_main(main))
        builtins.bind(self)

    def _run_main(self, main: Stmt) -> None:
        main({})
        # the program ends with its main thread; the others die with it
        self._end(None)

    # ---- scheduling
    def step(self) -> None:
        """Run every runnable thread until it uses physical time or ends."""
        if self.finished:
            return
        self.step_no += 1
        self._sched = greenlet.getcurrent()
        for th in list(self.threads):
            if self.finished:
                break
            if th.finished:
                continue
            owner = self._critical_owner
            if owner is not None and owner is not th and not owner.finished:
                continue
            if not self._ready(th):
                continue
            self._switch_to(th)
            while self._killed:
                self._discard(self._killed.pop())
        self.threads = [t for t in self.threads if not t.finished]

    def _ready(self, th: URThread) -> bool:
        w = th.wait_for
        if w is None:
            return self.step_no >= th.wake_step
        done = w.finished if isinstance(w, URThread) else bool(getattr(w, "finished", False))
        if done:
            th.wait_for = None
        return done

    def _switch_to(self, th: URThread) -> None:
        self.current = th
        th.iterations = 0
        if th.glet is None:
            th.glet = greenlet.greenlet(self._thread_main, parent=self._sched)
            th.glet.switch(th)
        else:
            th.glet.switch()

    def _thread_main(self, th: URThread) -> None:
        try:
            th.body()
        except ProgramStopped:
            pass
        except URScriptError as error:
            self._end(error)
        except RecursionError:
            self._end(URScriptError(f"recursion too deep in thread {th.name}"))
        except greenlet.GreenletExit:
            pass
        finally:
            th.finished = True
            if self._critical_owner is th:
                self._critical_owner = None

    def wait_steps(self, n: int) -> None:
        """Block the current thread for ``n`` >= 1 steps (``sync``, ``sleep``)."""
        th = self.current
        th.wake_step = self.step_no + max(1, n)
        self._yield(th)

    def wait_for(self, what: Any) -> None:
        """Block the current thread until ``what`` (a motion, a thread) is finished."""
        th = self.current
        th.wait_for = what
        th.wake_step = self.step_no + 1
        self._yield(th)

    def _yield(self, th: URThread) -> None:
        sched = self._sched
        if sched is None or th.glet is None or greenlet.getcurrent() is not th.glet:
            raise URScriptError("a blocking function was called outside a program thread")
        sched.switch()
        if self.finished or th.killed:
            raise ProgramStopped

    def start_thread(self, name: str, body: Callable[[], None]) -> URThread:
        """``run name()``: a new thread, runnable from the next step (the first at once)."""
        th = URThread(name, body, wake_step=self.step_no + (1 if self.step_no else 0))
        self.threads.append(th)
        return th

    def kill(self, handle: Any) -> None:
        """``kill``: end a thread (a value that is no running thread is ignored, as on the controller)."""
        if not isinstance(handle, URThread) or handle.finished:
            return
        handle.killed = True
        handle.finished = True
        if self._critical_owner is handle:
            self._critical_owner = None
        if handle is self.current:
            raise ProgramStopped
        self._killed.append(handle)  # unwound by the scheduler, whose greenlet is its parent

    def _discard(self, th: URThread) -> None:
        """Unwind a thread's greenlet; call only from the scheduler's own greenlet."""
        glet = th.glet
        th.glet = None
        if glet is not None and not glet.dead and glet is not greenlet.getcurrent():
            with contextlib.suppress(greenlet.error):
                glet.throw(greenlet.GreenletExit)  # unwinds it; control returns here

    def join(self, handle: Any) -> None:
        """``join``: wait for a thread to finish."""
        if not isinstance(handle, URThread):
            raise URScriptError(f"join needs a thread, got {type_name(handle)}")
        if handle is self.current:
            raise URScriptError("a thread cannot join itself")
        if not handle.finished:
            self.wait_for(handle)

    def enter_critical(self) -> None:
        """``enter_critical``: no other thread runs until the matching ``exit_critical``."""
        th = self.current
        th.critical += 1
        self._critical_owner = th

    def exit_critical(self) -> None:
        """``exit_critical``."""
        th = self.current
        if th.critical > 0:
            th.critical -= 1
        if th.critical == 0 and self._critical_owner is th:
            self._critical_owner = None

    def halt(self, line: int) -> None:
        """``halt``: the program ends here."""
        self._end(None)
        raise ProgramStopped

    def stop(self, error: URScriptError | None = None) -> None:
        """End the program now (from the controller: stop, watchdog, a fault)."""
        self._end(error, notify=False)

    def _end(self, error: URScriptError | None, notify: bool = True) -> None:
        if self.finished:
            return
        self.finished = True
        self.error = error
        for th in self.threads:
            th.finished = True
        if notify:
            self.on_finish(error)

    def close(self) -> None:
        """Unwind every thread's greenlet (call from the thread that steps the program)."""
        for th in [*self.threads, *self._killed]:
            th.finished = True
            try:
                self._discard(th)
            except Exception:  # a greenlet of another OS thread: left to the collector
                _log.debug("could not unwind thread %s", th.name, exc_info=True)
        self.threads = []

    @property
    def running_threads(self) -> int:
        """Threads alive (the main thread included)."""
        return sum(1 for t in self.threads if not t.finished)


def compile_program(text: str, builtins: Builtins,
                    on_finish: Callable[[URScriptError | None], None]) -> Interpreter:
    """Parse and compile ``text``; raise URScriptSyntaxError (a compile error) on any fault."""
    return Interpreter(ast.parse(text), builtins, on_finish)


def is_number(value: Any) -> bool:
    """An int or float (not a bool)."""
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
