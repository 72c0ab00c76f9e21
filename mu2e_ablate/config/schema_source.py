"""What the schema's source says that the running dataclasses do not, read with ``ast``
for the configuration reference (``config.reference``): each field's attribute docstring,
and the checks across fields, the ``_require(ok, key, accepted, value)`` calls of the
schema's methods, with the text of what they accept (a constant expression of the module's
names evaluated, a ``{key}`` placeholder left for a config's own value).
"""

from __future__ import annotations

import ast
import functools
import inspect
import sys
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

CHECK = "_require"
"""The schema's check across fields: ``_require(ok, key, accepted, value)``."""
BOUNDS_CHECK = "check_bounds"
"""The schema's validator of the declared bounds, called from ``__post_init__``."""


@dataclass(frozen=True)
class Check:
    """One ``_require`` call found in the source: the key it names and what it accepts."""

    key: str
    accepted: str
    where: str
    """``Class.method`` and line, for the notes."""
    before_bounds: bool = False
    """It runs before the method's ``check_bounds`` call (else after it)."""


@dataclass
class SourceInfo:
    """What the source of one module says that the running objects do not."""

    field_docs: dict[str, dict[str, str]] = field(default_factory=dict)
    """Class -> field -> attribute docstring."""
    checks: dict[str, list[Check]] = field(default_factory=dict)
    """Class -> the checks of its methods whose key was read, in source order."""
    unread: dict[str, list[str]] = field(default_factory=dict)
    """Class -> its checks whose key is no string literal."""


class _NotConstant(Exception):
    """An expression that needs a config's values (``self.x``) or a local variable."""


_OPERATORS: dict[type, Any] = {
    ast.Add: lambda a, b: a + b,
    ast.Sub: lambda a, b: a - b,
    ast.Mult: lambda a, b: a * b,
    ast.Div: lambda a, b: a / b,
    ast.FloorDiv: lambda a, b: a // b,
    ast.Pow: lambda a, b: a**b,
}
_FUNCTIONS: dict[str, Any] = {"list": list, "tuple": tuple, "len": len, "sorted": sorted}


def _evaluate(node: ast.expr, module: ModuleType) -> Any:
    """The value of a constant expression of ``module`` (its constants, arithmetic and a
    few builtins); raises ``_NotConstant`` for anything else. No ``eval``."""
    if isinstance(node, ast.Constant):
        return node.value
    if isinstance(node, ast.Name):
        value = getattr(module, node.id, None)
        if isinstance(value, int | float | str | tuple | list):
            return value
    if isinstance(node, ast.BinOp) and type(node.op) in _OPERATORS:
        left, right = _evaluate(node.left, module), _evaluate(node.right, module)
        return _OPERATORS[type(node.op)](left, right)
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        return -_evaluate(node.operand, module)
    if (
        isinstance(node, ast.Call)
        and isinstance(node.func, ast.Name)
        and node.func.id in _FUNCTIONS
        and not node.keywords
    ):
        return _FUNCTIONS[node.func.id](*(_evaluate(a, module) for a in node.args))
    raise _NotConstant


def _text(node: ast.expr, module: ModuleType, local: dict[str, ast.expr] | None = None) -> str:
    """An ``accepted`` argument as text: an f-string's constants evaluated, what depends on
    the config shown as ``{key}`` (``self.`` dropped; a local variable as the expression
    assigned to it, ``local``)."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return node.value
    parts = node.values if isinstance(node, ast.JoinedStr) else [node]
    out = []
    for part in parts:
        if isinstance(part, ast.Constant):
            out.append(str(part.value))
            continue
        expr = part.value if isinstance(part, ast.FormattedValue) else part
        if isinstance(expr, ast.Name) and local and expr.id in local:
            expr = local[expr.id]
        try:
            out.append(str(_evaluate(expr, module)))
        except (_NotConstant, TypeError, ArithmeticError):
            out.append("{" + ast.unparse(expr).replace("self.", "") + "}")
    return "".join(out)


def _argument(call: ast.Call, index: int, name: str) -> ast.expr | None:
    if len(call.args) > index:
        return call.args[index]
    return next((k.value for k in call.keywords if k.arg == name), None)


def _calls_to(node: ast.AST, name: str) -> list[ast.Call]:
    """The calls of the function ``name`` below ``node``, in source order."""
    calls = [
        n
        for n in ast.walk(node)
        if isinstance(n, ast.Call) and isinstance(n.func, ast.Name) and n.func.id == name
    ]
    return sorted(calls, key=lambda c: (c.lineno, c.col_offset))


def _method_checks(
    method: ast.FunctionDef, where: str, module: ModuleType
) -> tuple[list[Check], list[str]]:
    """The ``_require`` calls of ``method``: those whose key is a string literal, and the
    others as notes."""
    local = {
        a.targets[0].id: a.value
        for a in ast.walk(method)
        if isinstance(a, ast.Assign) and len(a.targets) == 1 and isinstance(a.targets[0], ast.Name)
    }
    bounds_at = [c.lineno for c in _calls_to(method, BOUNDS_CHECK)]
    checks: list[Check] = []
    unread: list[str] = []
    for call in _calls_to(method, CHECK):
        at = f"{where} (line {call.lineno})"
        key = _argument(call, 1, "key")
        if not (isinstance(key, ast.Constant) and isinstance(key.value, str)):
            unread.append(f"{at}: {CHECK}(..., {ast.unparse(key) if key else '?'}, ...)")
            continue
        node = _argument(call, 2, "accepted")
        accepted = _text(node, module, local) if node is not None else "?"
        before = bool(bounds_at) and call.lineno < bounds_at[0]
        checks.append(Check(key.value, accepted, at, before))
    return checks, unread


@functools.cache
def source_info(module_name: str) -> SourceInfo:
    """Attribute docstrings and ``_require`` checks of the classes of module ``module_name``."""
    module = sys.modules[module_name]
    tree = ast.parse(Path(inspect.getfile(module)).read_text())
    info = SourceInfo()
    for cls in (n for n in tree.body if isinstance(n, ast.ClassDef)):
        docs: dict[str, str] = {}
        for stmt, after in zip(cls.body, [*cls.body[1:], None]):
            if (
                isinstance(stmt, ast.AnnAssign)
                and isinstance(stmt.target, ast.Name)
                and isinstance(after, ast.Expr)
                and isinstance(after.value, ast.Constant)
                and isinstance(after.value.value, str)
            ):
                docs[stmt.target.id] = inspect.cleandoc(after.value.value)
        info.field_docs[cls.name] = docs
        info.checks[cls.name], info.unread[cls.name] = [], []
        for method in (n for n in cls.body if isinstance(n, ast.FunctionDef)):
            checks, unread = _method_checks(method, f"{cls.name}.{method.name}", module)
            info.checks[cls.name] += checks
            info.unread[cls.name] += unread
    return info
