"""Core layer: float64 and input checks, small linear algebra, lazy exports, the compiled-program hook."""

from ._checks import (
    X64_HINT as X64_HINT,
    as_float64 as as_float64,
    TINY_B as TINY_B,
    check_count as check_count,
    check_fractions as check_fractions,
    check_n_boxes as check_n_boxes,
    check_positive_B as check_positive_B,
    check_tolerance as check_tolerance,
    is_concrete as is_concrete,
    require_float64 as require_float64,
    require_x64 as require_x64,
)
from ._guards import refuse_derivatives as refuse_derivatives
from ._lazy import lazy_exports as lazy_exports
from ._linalg import eig as eig, eigvals as eigvals
from ._programs import compiled as compiled, set_program_compiler as set_program_compiler
