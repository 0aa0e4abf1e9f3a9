"""Safe evaluator for OBD-II PID equations (``A * 32 / 25``, ``(A*256+B)/100-327.68``, ``{A:7}``).

The equations come from files, so they are never given to ``eval``. An equation is parsed
with :mod:`ast` and every node is checked against a short allow-list: numbers, byte names
(``A`` .. ``Z`` then ``AA`` .. ``AZ``, ... for the 27th byte on), ``+ - * / // % **``,
parentheses, unary minus/plus, and ``{X:n}`` = bit ``n`` (0 = least significant) of byte
``X``. Anything else (calls, attributes, subscripts, strings, comparisons, lambdas, names
that are not byte names) is refused with a reason. The checked tree is turned into nested
closures, so evaluation is fast and cannot reach anything but the response bytes.
"""

from __future__ import annotations

import ast
import operator
import re
from dataclasses import dataclass
from typing import Callable

from pipeline.errors import KerbError

#: Longest equation accepted (the Prius table's longest is ~40 characters).
MAX_LEN = 200
#: Largest exponent allowed for ``**`` (keeps ``9**9**9`` from eating the machine).
MAX_EXPONENT = 64

_BIT = re.compile(r"\{\s*([A-Z]{1,2})\s*:\s*([0-7])\s*\}")
_BYTE_NAME = re.compile(r"^[A-Z]{1,2}$")
_BINOPS = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul, ast.Div: operator.truediv,
           ast.FloorDiv: operator.floordiv, ast.Mod: operator.mod, ast.Pow: operator.pow}


class EquationError(KerbError):
    """An equation that is not allowed, or that cannot be evaluated on a response."""


def byte_index(name: str) -> int:
    """``A`` -> 0, ``Z`` -> 25, ``AA`` -> 26, ``AB`` -> 27 ..."""
    if len(name) == 1:
        return ord(name) - 65
    return 26 * (ord(name[0]) - 64) + (ord(name[1]) - 65)


@dataclass(frozen=True)
class Equation:
    """A checked PID equation: call it with the response data bytes."""

    text: str
    needs: int                      # number of data bytes the equation reads
    _fn: Callable[[bytes], float]

    def __call__(self, data: bytes) -> float:
        if len(data) < self.needs:
            raise EquationError(f"equation {self.text!r} reads byte {self.needs} but the response has {len(data)}")
        try:
            return float(self._fn(data))
        except ZeroDivisionError:
            raise EquationError(f"equation {self.text!r}: division by zero on this response") from None
        except OverflowError:
            raise EquationError(f"equation {self.text!r}: result too large") from None


def compile_equation(text: str) -> Equation:
    """Check and compile one equation.

    Raises
    ------
    EquationError
        The equation uses anything outside the allow-list (the message says what).
    """
    if not isinstance(text, str) or not text.strip():
        raise EquationError("empty equation")
    if len(text) > MAX_LEN:
        raise EquationError(f"equation longer than {MAX_LEN} characters")
    if "_" in text:
        raise EquationError(f"equation {text!r}: '_' is not allowed")
    # {A:7} -> a reserved name _bit_A_7, so the rest is plain Python expression syntax.
    src = _BIT.sub(lambda m: f" _bit_{m.group(1)}_{m.group(2)} ", text.strip()).strip()
    if "{" in src or "}" in src:
        raise EquationError(f"equation {text!r}: bit access must look like {{A:7}}")
    try:
        tree = ast.parse(src, mode="eval")
    except SyntaxError as e:
        raise EquationError(f"equation {text!r}: not an arithmetic expression ({e.msg})") from None
    needs = [0]
    fn = _build(tree.body, text, needs)
    return Equation(text=text, needs=needs[0], _fn=fn)


def _build(node, text: str, needs: list) -> Callable[[bytes], float]:
    if isinstance(node, ast.Constant):
        v = node.value
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise EquationError(f"equation {text!r}: constant {v!r} is not a number")
        return lambda d, v=v: v
    if isinstance(node, ast.Name):
        name = node.id
        m = re.fullmatch(r"_bit_([A-Z]{1,2})_([0-7])", name)
        if m:
            i, b = byte_index(m.group(1)), int(m.group(2))
            needs[0] = max(needs[0], i + 1)
            return lambda d, i=i, b=b: (d[i] >> b) & 1
        if not _BYTE_NAME.match(name):
            raise EquationError(f"equation {text!r}: {name!r} is not a byte name (A..Z, AA..)")
        i = byte_index(name)
        needs[0] = max(needs[0], i + 1)
        return lambda d, i=i: d[i]
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
        inner = _build(node.operand, text, needs)
        return (lambda d: -inner(d)) if isinstance(node.op, ast.USub) else inner
    if isinstance(node, ast.BinOp) and type(node.op) in _BINOPS:
        left = _build(node.left, text, needs)
        right = _build(node.right, text, needs)
        op = _BINOPS[type(node.op)]
        if isinstance(node.op, ast.Pow):
            def power(d):
                base, exp = left(d), right(d)
                if abs(exp) > MAX_EXPONENT or abs(base) > 1e6:
                    raise EquationError(f"equation {text!r}: power {base!r} ** {exp!r} out of bounds")
                return base ** exp
            return power
        return lambda d: op(left(d), right(d))
    raise EquationError(f"equation {text!r}: {type(node).__name__} is not allowed "
                        "(only numbers, byte names, + - * / // % **, parentheses, {A:7})")
