"""Mutation check of the ACER update (``make mutants``): each hand-made mutant below changes one
term of the update on the path the trainer runs; it is applied to a copy of the package in a
temporary directory, the fast ACER tests run against that copy, and the first test that fails
is printed. A mutant that no test kills is a hole in the suite (exit code 1).

    python tests/mutants.py            # every mutant
    python tests/mutants.py -k kl      # the mutants whose name contains "kl"
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: The fast tests a mutant of the update must fail (all of them are in ``make test``).
TESTS = [
    "tests/test_acer_kernels.py",
    "tests/test_acer.py",
    "tests/test_acer_update.py",
]
ACER = "beta_rl/objectives/acer.py"
KERNELS = "beta_rl/objectives/acer_kernels.py"
TRAINER = "beta_rl/trainers/acer.py"

#: (name, file, original text, mutated text): each original occurs exactly once in its file.
MUTANTS = [
    (
        "sign of the truncated importance-weighted term",
        ACER,
        "coeff = torch.stack([weight * (q_opc - v), correction * (q_prime - v)])",
        "coeff = torch.stack([weight * (v - q_opc), correction * (q_prime - v)])",
    ),
    (
        "sign of the bias-correction term",
        ACER,
        "coeff = torch.stack([weight * (q_opc - v), correction * (q_prime - v)])",
        "coeff = torch.stack([weight * (q_opc - v), correction * (v - q_prime)])",
    ),
    (
        "sign of the entropy bonus (closed form)",
        KERNELS,
        "((c.to(d.dtype) * d).reshape(-1, *dh.shape).sum(0) + entropy_coeff * dh)",
        "((c.to(d.dtype) * d).reshape(-1, *dh.shape).sum(0) - entropy_coeff * dh)",
    ),
    (
        "sign of the entropy bonus (autograd)",
        KERNELS,
        "(c_log_prob * self._log_prob).sum() + entropy_coeff * self._entropy.sum()",
        "(c_log_prob * self._log_prob).sum() - entropy_coeff * self._entropy.sum()",
    ),
    (
        "sign of loss_objective",
        ACER,
        "loss_objective = -(phi * z).sum(-1).mean()",
        "loss_objective = (phi * z).sum(-1).mean()",
    ),
    (
        "sign of the critic's V term",
        ACER,
        "0.5 * (q_ret - q_tilde).pow(2).mean() + 0.5 * (value_target - value).pow(2).mean()",
        "0.5 * (q_ret - q_tilde).pow(2).mean() - 0.5 * (value_target - value).pow(2).mean()",
    ),
    (
        "sign of the closed-form KL gradient k (Beta)",
        KERNELS,
        "self._dkl = (psi_aq - psi_ap + common, psi_bq - psi_bp + common)",
        "self._dkl = (psi_ap - psi_aq - common, psi_bp - psi_bq - common)",
    ),
    (
        "truncation c: no truncation of the importance weight",
        ACER,
        "return rho.clamp(max=truncation), (1.0 - truncation / rho_prime).clamp_min(0.0)",
        "return rho, (1.0 - truncation / rho_prime).clamp_min(0.0)",
    ),
    (
        "truncation c: the bias correction's c",
        ACER,
        "return rho.clamp(max=truncation), (1.0 - truncation / rho_prime).clamp_min(0.0)",
        "return rho.clamp(max=truncation), (1.0 - 1.0 / rho_prime).clamp_min(0.0)",
    ),
    (
        "trust region: projection only where kᵀg < δ",
        ACER,
        "excess = ((k * g).sum(-1) - delta).clamp_min(0.0)",
        "excess = ((k * g).sum(-1) - delta).clamp_max(0.0)",
    ),
    (
        "trust region: z = g + coef·k",
        ACER,
        "return g - coef.unsqueeze(-1) * k",
        "return g + coef.unsqueeze(-1) * k",
    ),
    (
        "Retrace: λ dropped from the traces",
        ACER,
        "traces = self.lmbda * rho.pow(1.0 / dim).clamp(max=1.0)",
        "traces = rho.pow(1.0 / dim).clamp(max=1.0)",
    ),
    (
        "Retrace: c = min(1, ρ) instead of min(1, ρ^(1/d))",
        ACER,
        "traces = self.lmbda * rho.pow(1.0 / dim).clamp(max=1.0)",
        "traces = self.lmbda * rho.clamp(max=1.0)",
    ),
    (
        "Retrace: a terminated step bootstraps",
        ACER,
        "bootstrap = torch.where(terminated, torch.zeros_like(next_values), next_values)",
        "bootstrap = next_values",
    ),
    (
        "Retrace: the segment's end does not bootstrap",
        ACER,
        "cut[..., -1] = True  # the segment's end bootstraps like a truncation",
        "cut[..., -1] = cut[..., -1]",
    ),
    (
        "SDN: no baseline (1/n)·Σ A(s, uᵢ)",
        ACER,
        "q_tilde = value + adv[0] - adv_mean",
        "q_tilde = value + adv[0]",
    ),
    (
        "average network: decay α and 1 − α swapped",
        TRAINER,
        "weight = 1.0 - self.eps",
        "weight = self.eps",
    ),
    (
        "Q^opc: the policy gradient uses Q^ret",
        ACER,
        "torch.stack([traces, torch.ones_like(traces)]),",
        "torch.stack([traces, traces]),",
    ),
]


def apply(root: Path, file: str, original: str, mutated: str) -> None:
    path = root / file
    text = path.read_text()
    if text.count(original) != 1:
        raise SystemExit(f"mutant text found {text.count(original)} times in {file}: {original}")
    path.write_text(text.replace(original, mutated))


def killer(output: str) -> str | None:
    """The first failing test in pytest's output (``-x -rfE``), or None."""
    match = re.search(r"^(?:FAILED|ERROR) (\S+)", output, re.MULTILINE)
    return match.group(1) if match else None


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("-k", default="", help="only the mutants whose name contains this")
    args = parser.parse_args()
    chosen = [m for m in MUTANTS if args.k.lower() in m[0].lower()]
    survivors = []
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / "repo"
        for name in ("beta_rl", "tests", "conf"):
            shutil.copytree(ROOT / name, copy / name, ignore=shutil.ignore_patterns("__pycache__"))
        shutil.copy(ROOT / "pyproject.toml", copy / "pyproject.toml")  # pytest's options
        env = {**os.environ, "PYTHONPATH": str(copy), "OMP_NUM_THREADS": "1"}
        command = [sys.executable, "-m", "pytest", "-x", "-q", "-rfE", "-p", "no:cacheprovider"]
        clean = subprocess.run(
            [*command, *TESTS], cwd=copy, env=env, capture_output=True, text=True
        )
        if clean.returncode != 0:
            print(clean.stdout[-3000:])
            raise SystemExit("the tests fail without a mutant: fix them first")
        for index, (name, file, original, mutated) in enumerate(chosen, 1):
            for source in (ACER, KERNELS, TRAINER):  # every mutant starts from the clean code
                shutil.copy(ROOT / source, copy / source)
            apply(copy, file, original, mutated)
            start = time.perf_counter()
            run = subprocess.run(
                [*command, *TESTS], cwd=copy, env=env, capture_output=True, text=True
            )
            took = time.perf_counter() - start
            test = killer(run.stdout) if run.returncode != 0 else None
            verdict = f"killed by {test}" if test else "SURVIVED"
            print(f"{index:2d}. {name} ({file}): {verdict} [{took:.0f} s]", flush=True)
            if test is None:
                survivors.append(name)
    print(f"\n{len(chosen) - len(survivors)} of {len(chosen)} mutants killed")
    return 1 if survivors else 0


if __name__ == "__main__":
    sys.exit(main())
