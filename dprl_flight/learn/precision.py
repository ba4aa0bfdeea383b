"""The learner's precision: `train.bf16 = "auto"` resolved for the machine the run is on.

bf16 autocast pays only where the hardware computes in bf16: on a CPU with AMX (`amx_bf16`) or AVX512-BF16
(`avx512_bf16`), where oneDNN's bf16 kernels run natively (~30 % faster than fp32 on the CI machine, an AMX Xeon;
1.09-1.18x on an AMD Zen 4 EPYC with AVX512-BF16 and no AMX, docs/results/memory_format_ab.json); elsewhere
(AVX2, AVX-512 without BF16) the bf16 kernels are emulated and the learner is several times slower (measured 8.7x on
an AVX2-only AMD EPYC). So "auto" reads the CPU's flags from /proc/cpuinfo (Linux, x86); where no x86 flags can be
read (another OS, another architecture) a short timed probe of the learner's kind of work (a convolution and a
matmul, fp32 against bf16 autocast, ~0.1-0.3 s) decides. On CUDA: on where torch.cuda.is_bf16_supported().
`true` / `false` force it either way.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass
from pathlib import Path

NATIVE_BF16_FLAGS = ("amx_bf16", "avx512_bf16")
CPUINFO = Path("/proc/cpuinfo")
# the probe turns bf16 on only when it is clearly faster than fp32 (timings of a fraction of a second jitter)
PROBE_MARGIN = 0.9


@dataclass(frozen=True)
class Precision:
    """The resolved choice: bf16 autocast on or off, what was asked for (`setting`) and why."""

    bf16: bool
    setting: bool | str
    reason: str

    @property
    def name(self) -> str:
        return "bf16" if self.bf16 else "fp32"

    def describe(self) -> str:
        """'fp32 (auto: CPU has no AMX/AVX512-BF16)', 'bf16 autocast (forced: train.bf16 = true)', ..."""
        return f"{'bf16 autocast' if self.bf16 else 'fp32'} ({self.reason})"

    def record(self) -> dict:
        return {"bf16": self.bf16, "setting": self.setting, "reason": self.reason}


def cpu_flags(text: str | None = None) -> set[str] | None:
    """The x86 feature flags of /proc/cpuinfo (or of `text`, its contents); None where there are none to read
    (no such file, or no `flags` line: another OS, or an ARM CPU, whose cpuinfo names `Features`)."""
    if text is None:
        try:
            text = CPUINFO.read_text(errors="replace")
        except OSError:
            return None
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if sep and key.strip() == "flags":
            return set(value.split())
    return None


def cpu_native_bf16(flags: set[str]) -> tuple[bool, str]:
    """bf16 on where the CPU has a native bf16 unit, from its flags; and the reason in words."""
    have = [f for f in NATIVE_BF16_FLAGS if f in flags]
    if have:
        return True, "CPU has " + " and ".join(f.upper().replace("_", "-", 1) if f.startswith("avx") else "AMX"
                                                 for f in have)
    return False, "CPU has no AMX/AVX512-BF16"


def probe_bf16(budget_s: float = 0.3) -> tuple[bool, float]:
    """Times a small conv + matmul (the learner's kind of work) in fp32 and under bf16 autocast on the CPU,
    alternating, and returns (bf16 is clearly faster, bf16 time / fp32 time); best of a few repeats, within about
    `budget_s` seconds."""
    import torch

    gen = torch.Generator().manual_seed(0)
    x = torch.randn(64, 16, 24, 24, generator=gen)
    w = torch.randn(32, 16, 3, 3, generator=gen)
    a = torch.randn(128, 512, generator=gen)
    b = torch.randn(512, 512, generator=gen)

    def work():
        torch.nn.functional.conv2d(x, w, padding=1)
        a @ b

    def once(bf16: bool) -> float:
        t0 = time.perf_counter()
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            work()
        return time.perf_counter() - t0

    once(False), once(True)  # first calls pick and build the kernels
    best = {False: float("inf"), True: float("inf")}
    deadline = time.perf_counter() + budget_s
    for i in range(50):
        for bf16 in (False, True):
            best[bf16] = min(best[bf16], once(bf16))
        if i >= 2 and time.perf_counter() > deadline:
            break
    ratio = best[True] / best[False]
    return ratio < PROBE_MARGIN, ratio


@functools.lru_cache(maxsize=None)
def _auto_cpu() -> tuple[bool, str]:
    flags = cpu_flags()
    if flags is not None:
        return cpu_native_bf16(flags)
    faster, ratio = probe_bf16()
    return faster, f"no CPU flags to read; timed probe: bf16 {ratio:.2f}x the fp32 time"


def resolve_precision(setting: bool | str, device: str = "cpu") -> Precision:
    """`train.bf16` (True, False or "auto") on `device` ("cpu", "cuda", "cuda:0", a torch.device) -> Precision.
    The CPU's answer is worked out once per process (the probe costs a fraction of a second)."""
    kind = str(device).split(":")[0]
    if isinstance(setting, bool):
        return Precision(setting, setting, f"forced: train.bf16 = {'true' if setting else 'false'}")
    if setting != "auto":
        raise ValueError(f"train.bf16: expected \"auto\", true or false, got {setting!r}")
    if kind == "cuda":
        import torch

        ok = bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
        return Precision(ok, setting, "auto: " + ("the GPU supports bf16" if ok else "the GPU has no bf16 support"))
    on, why = _auto_cpu()
    return Precision(on, setting, f"auto: {why}")


def annotate_config(path: str | Path, precision: Precision) -> None:
    """Heads a run's config.toml with the precision the run resolved (a TOML comment: the file still loads as the
    run's config, and `train.bf16` in it stays what was asked for, so a run resumed on another machine resolves
    "auto" again for that machine)."""
    path = Path(path)
    lines = [f"# precision: {precision.describe()}"]
    if precision.setting == "auto":
        lines.append('# (train.bf16 = "auto" is resolved on the machine that runs: a run resumed elsewhere resolves '
                     "it again there)")
    text = path.read_text()
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text("\n".join(lines) + "\n" + text)
    tmp.replace(path)
