"""The C99 source of a ``FixedPlan``: ``controller.h``, ``controller.c`` and ``check.c``.

The step is straight-line code with every constant folded in, no dynamic memory, no
library call. The fixed-point build (the default) is integer arithmetic only, with the
rounding and saturation of ``deploy.formats`` written out; ``-DMU2E_CTL_FLOAT`` compiles
the same source in double precision with the float coefficients. Right shifts of negative
numbers go through ``MU2E_SHR`` (floor division by 2^s written without the
implementation-defined ``>>`` of a negative value) and left shifts are multiplications, so
the integers are those of C99 on any C99 compiler. Words wider than 32 bits or
accumulators wider than 62 use ``__int128``, a GCC and Clang extension, not C99.

``check.c`` replays ``trace.csv`` through the step: it exits 0 when every command is
bit-identical to the emulation's, else prints the first step that differs and exits 1.
"""

from __future__ import annotations

import re

from mu2e_ablate.deploy.plan import FixedDot, FixedPlan
from mu2e_ablate.deploy.program import Dot, Program

CHECK_COMMAND = (
    "cc -std=c99 -O2 -Wall -ffp-contract=off -o check check.c controller.c && ./check trace.csv"
)
"""The one-line build and check of an export directory (``-DMU2E_CTL_FLOAT``: the float build)."""

INT64_MAX = (1 << 63) - 1


def c_int(value: int, wide: bool) -> str:
    """An integer literal of the accumulator's type (``acc_t``)."""
    if -INT64_MAX <= value <= INT64_MAX:
        return f"((acc_t)INT64_C({value}))"
    if value == -INT64_MAX - 1:
        return "((acc_t)INT64_MIN)"
    if not wide:
        raise ValueError(f"integer {value} needs a wide accumulator")
    hi, lo = value >> 64, value & ((1 << 64) - 1)
    return f"((acc_t)INT64_C({hi}) * MU2E_TWO32 * MU2E_TWO32 + (acc_t)UINT64_C({lo}))"


def comment_text(text: str) -> str:
    """``text`` made safe inside one line of a C block comment: control characters, the
    backslash and non-ASCII as Python's escapes (a newline is the two characters ``\\n``),
    and ``*/``, ``/*`` and trigraph-forming ``??`` broken by a backslash, so outside text
    (a run id, a name, a path) can neither end the comment nor start another line."""
    safe = text.encode("unicode_escape").decode("ascii")
    safe = safe.replace("*/", "*\\/").replace("/*", "/\\*")
    return re.sub(r"\?(?=\?)", r"?\\", safe)


def _float(value: float) -> str:
    return repr(float(value))


def _shifted(expr: str, shift: int, rounding: str) -> str:
    if shift == 0:
        return expr
    if shift < 0:
        return f"({expr} * ((acc_t)1 << {-shift}))"
    macro = "MU2E_RND" if rounding == "half_up" else "MU2E_SHR"
    return f"{macro}({expr}, {shift})"


def _fixed_dot(d: FixedDot, plan: FixedPlan, env: dict[str, str]) -> str:
    """The expression of a dot's saturated result."""
    wide = plan.words.wide
    parts = [c_int(d.constant, wide)] if d.constant else []
    for t in d.terms:
        sig = f"(acc_t){env[t.signal]}"
        product = sig if t.code is None else f"{sig} * {c_int(t.code, wide)}"
        parts.append(_shifted(product, t.shift, plan.words.rounding))
    acc = " + ".join(parts) if parts else "(acc_t)0"
    lo, hi = d.out.lo, d.out.hi
    rounded = _shifted(f"({acc})", d.out_shift, plan.words.rounding)
    return f"MU2E_SAT({rounded}, {c_int(lo, wide)}, {c_int(hi, wide)})"


def _float_dot(d: Dot, env: dict[str, str]) -> str:
    """The double expression of a dot, summed in the emulation's order."""
    acc = "0.0"
    for t in d.terms:
        term = (
            env[t.signal] if t.coefficient is None else f"{_float(t.coefficient)} * {env[t.signal]}"
        )
        acc = f"({acc} + {term})"
    return f"({acc} + {_float(d.constant)})"


def _fields(program: Program) -> list[str]:
    words = ["e", "prev_e", "rate", "prev_rate", "act"]
    if program.integrator is not None:
        words.append("I")
    words += [s for r in program.resonators for s in r.states]
    return words


def header(plan: FixedPlan, banner: str) -> str:
    """``controller.h``: the state, the formats, ``init``, ``command`` and ``step``."""
    program, f = plan.program, plan.formats
    word = "__int128" if plan.words.wide else "int64_t"
    fields = "\n".join(f"    mu2e_word {name};" for name in _fields(program))
    return f"""/* {comment_text(banner)} */
#ifndef MU2E_CTL_H
#define MU2E_CTL_H
#include <stdint.h>

/* The monitor's sample x [nominal rate] and the command [full actuator range, clipped to
 * [-1, 1]]. Fixed build: words of Q({f["x"].bits}, {f["x"].frac}) and Q({f["act"].bits}, {f["act"].frac}) (value = word / 2^frac). */
#define MU2E_CTL_INPUT_FRAC {f["x"].frac}
#define MU2E_CTL_OUTPUT_FRAC {f["act"].frac}
#define MU2E_CTL_FILL_BINS {program.spec.fill_bins}

#ifdef MU2E_CTL_FLOAT
typedef double mu2e_word;
typedef double mu2e_sample;
typedef double mu2e_command;
#else
typedef {word} mu2e_word;
typedef int64_t mu2e_sample;
typedef int64_t mu2e_command;
#endif

typedef struct {{
    int32_t n;       /* samples seen since init */
    int32_t counted; /* live samples (after fill-up) */
    mu2e_word over;  /* live samples with x >= 1 */
{fields}
}} mu2e_ctl_state;

/* Start of a spill: every state word 0. */
void mu2e_ctl_init(mu2e_ctl_state *s);
/* The command of this step from the samples seen so far (the first: before any sample). */
mu2e_command mu2e_ctl_command(mu2e_ctl_state *s);
/* Observe the sample x_t of the step just taken and return the next step's command. */
mu2e_command mu2e_ctl_step(mu2e_ctl_state *s, mu2e_sample x);

#endif
"""


def source(plan: FixedPlan, banner: str) -> str:
    """``controller.c``: both builds of the step."""
    program, w = plan.program, plan.words
    spec = program.spec
    acc = "__int128" if w.wide else "int64_t"
    state = {name: f"s->{name}" for name in _fields(program)}
    # The updates read the new error (a local), the command the words after the update.
    update_env = {**state, "e": "e"}
    command_env = {**state, "D": "D", "CD": "CD", "Over1": "Over1"}
    inp = plan.formats["x"]

    def resonators(fixed: bool) -> str:
        lines = []
        for k, (res, dots) in enumerate(zip(program.resonators, plan.resonator_updates)):
            lines.append(f"    {{ /* resonator {k}: {res.hz:g} Hz ({program.realisation}) */")
            for name, d, fd in zip(res.states, res.updates, dots):
                expr = _fixed_dot(fd, plan, update_env) if fixed else _float_dot(d, update_env)
                lines.append(f"        const mu2e_word {name}_new = {expr};")
            for name in res.states:
                lines.append(f"        s->{name} = {name}_new;")
            lines.append("    }")
        return "\n".join(lines)

    def integrator(fixed: bool) -> str:
        if program.integrator is None or plan.integrator is None:
            return ""
        expr = (
            _fixed_dot(plan.integrator, plan, update_env)
            if fixed
            else _float_dot(program.integrator, update_env)
        )
        return f"    s->I = {expr};"

    fields = _fields(program)
    zero = "\n".join(f"    s->{name} = 0;" for name in fields)
    lo, hi = c_int(-(1 << (w.data_bits - 1)), w.wide), c_int((1 << (w.data_bits - 1)) - 1, w.wide)
    over1 = plan.formats["Over1"].frac
    return f"""/* {comment_text(banner)} */
#include "controller.h"

#ifndef MU2E_CTL_FLOAT
typedef {acc} acc_t;
/* floor(v / 2^s) for any sign, without right-shifting a negative value */
#define MU2E_SHR(v, s) ((v) >= 0 ? (v) >> (s) : ~(~(v) >> (s)))
/* round half up: floor(v / 2^s + 1/2) */
#define MU2E_RND(v, s) MU2E_SHR((v) + ((acc_t)1 << ((s) - 1)), (s))
#define MU2E_SAT(v, lo, hi) ((v) < (lo) ? (lo) : (v) > (hi) ? (hi) : (v))
#define MU2E_TWO32 ((acc_t)4294967296)
#endif

void mu2e_ctl_init(mu2e_ctl_state *s)
{{
    s->n = 0;
    s->counted = 0;
    s->over = 0;
{zero}
}}

mu2e_command mu2e_ctl_command(mu2e_ctl_state *s)
{{
#ifdef MU2E_CTL_FLOAT
    const double D = s->e - s->prev_e;
    const double CD = s->rate - s->prev_rate;
    const double Over1 = s->over / (double)(s->counted > 1 ? s->counted : 1);
    double a = {_float_dot(program.output, command_env)};
    a = a < -{_float(spec.clip)} ? -{_float(spec.clip)} : a > {_float(spec.clip)} ? {_float(spec.clip)} : a;
#else
    const acc_t D = MU2E_SAT((acc_t)s->e - (acc_t)s->prev_e, {lo}, {hi});
    const acc_t CD = MU2E_SAT((acc_t)s->rate - (acc_t)s->prev_rate, {lo}, {hi});
    const acc_t Over1 = (acc_t)s->over * ((acc_t)1 << {over1}) / (s->counted > 1 ? s->counted : 1);
    acc_t a = {_fixed_dot(plan.output, plan, command_env)};
    a = MU2E_SAT(a, {c_int(-plan.clip, w.wide)}, {c_int(plan.clip, w.wide)});
#endif
    (void)D;
    (void)CD;
    (void)Over1;
    s->act = (mu2e_word)a;
    return (mu2e_command)a;
}}

mu2e_command mu2e_ctl_step(mu2e_ctl_state *s, mu2e_sample x)
{{
    const int live = s->n >= MU2E_CTL_FILL_BINS;
#ifdef MU2E_CTL_FLOAT
    const double e = live ? x - {_float(spec.setpoint)} : 0.0;
    const double rate = live ? x : 0.0;
    if (live) {{
        s->counted += 1;
        s->over += x >= 1.0;
    }}
{resonators(False)}
{integrator(False)}
#else
    const acc_t e = live ? MU2E_SAT((acc_t)x - {c_int(plan.one_in, w.wide)}, {lo}, {hi}) : 0;
    const acc_t rate = live ? (acc_t)x : 0;
    if (live) {{
        s->counted += 1;
        s->over += (acc_t)x >= {c_int(plan.one_in, w.wide)};
    }}
{resonators(True)}
{integrator(True)}
#endif
    if (s->n < INT32_MAX) s->n += 1;
    s->prev_e = s->e;
    s->e = (mu2e_word)e;
    s->prev_rate = s->rate;
    s->rate = (mu2e_word)rate;
    return mu2e_ctl_command(s);
}}
/* input format: Q({inp.bits}, {inp.frac}) */
"""


CHECK_C = r"""/* Replays trace.csv through the exported step (see README): exit 0 when every command
 * equals the emulation's bit for bit (the float build: to 1e-12), else the first step
 * that differs and exit 1. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include "controller.h"

int main(int argc, char **argv)
{
    const char *path = argc > 1 ? argv[1] : "trace.csv";
    FILE *f = fopen(path, "r");
    char line[512];
    long step, rows = 0;
    double sample, want_float;
    long long sample_code, want_code, previous_code = 0;
    double previous_sample = 0.0;
    mu2e_ctl_state s;
    if (f == NULL || fgets(line, sizeof line, f) == NULL) {
        fprintf(stderr, "check: cannot read %s\n", path);
        return 2;
    }
    mu2e_ctl_init(&s);
    while (fgets(line, sizeof line, f) != NULL) {
        if (sscanf(line, "%ld,%lf,%lld,%lld,%lf", &step, &sample, &sample_code, &want_code,
                   &want_float) != 5) {
            fprintf(stderr, "check: %s: unreadable row %ld: %s", path, rows + 1, line);
            return 2;
        }
#ifdef MU2E_CTL_FLOAT
        {
            const double got = rows == 0 ? mu2e_ctl_command(&s) : mu2e_ctl_step(&s, previous_sample);
            if (fabs(got - want_float) > 1e-12) {
                printf("step %ld differs: float command %.17g, trace %.17g\n", step, got, want_float);
                return 1;
            }
        }
#else
        {
            const long long got = (long long)(rows == 0 ? mu2e_ctl_command(&s)
                                                        : mu2e_ctl_step(&s, previous_code));
            if (got != want_code) {
                printf("step %ld differs: command word %lld, trace %lld\n", step, got, want_code);
                return 1;
            }
        }
#endif
        previous_code = sample_code;
        previous_sample = sample;
        rows += 1;
    }
    fclose(f);
    (void)previous_code; /* each build reads one of the two */
    (void)previous_sample;
    if (rows == 0) {
        fprintf(stderr, "check: %s holds no step\n", path);
        return 2;
    }
    printf("check: %ld commands identical\n", rows);
    return 0;
}
"""
