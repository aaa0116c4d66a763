"""The error root of ``export/``: what ``vanp-export`` turns into a one-line message instead of a traceback.

:class:`ExportError` is bad input to an export (a checkpoint that cannot be exported, an output directory
that must not be replaced, a bad option): exit code 2. :class:`ExportCheckError` is an artifact that was
built but failed one of its checks (parity, latency, int8 tolerance): exit code 1. Torch-free and free of
``training``; the contract's own refusals stay :class:`export.contract.ContractError`.
"""

from __future__ import annotations


class ExportError(Exception):
    """Bad input to an export: the message names the problem and the expectation (exit 2)."""


class ExportCheckError(ExportError):
    """An exported artifact failed a check; nothing was published (exit 1)."""
