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
from ._batching import pad_rows as pad_rows, round_up as round_up
from ._guards import refuse_derivatives as refuse_derivatives
from ._lazy import lazy_exports as lazy_exports
from ._linalg import (
    UNSTABLE_TOL as UNSTABLE_TOL,
    classify_eigenvalues as classify_eigenvalues,
    eig as eig,
    eigvals as eigvals,
    solve_small as solve_small,
)
from ._roots import (
    bisect as bisect,
    bisect_sign_change as bisect_sign_change,
    first_crossing as first_crossing,
    golden_best as golden_best,
    golden_minimum as golden_minimum,
    golden_start as golden_start,
    golden_steps as golden_steps,
    implicit_root as implicit_root,
    newton_polish as newton_polish,
    newton_system as newton_system,
)
from ._programs import (CPU_COMPILE_OPTIONS as CPU_COMPILE_OPTIONS, compile_options as compile_options, compiled as compiled,
                        cpu_options_unless_set as cpu_options_unless_set,
                        set_program_compiler as set_program_compiler)
