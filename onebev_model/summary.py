"""Parameter count per component of a model (the table ``onebev-summary NAME`` prints)."""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import torch
from torch import nn

from onebev_model.model import build_model


def count_parameters(module: nn.Module) -> int:
    """Learnable tensor elements of ``module`` (frozen ones included; buffers such as BN statistics not)."""
    return sum(p.numel() for p in module.parameters())


def _subcomponents(module: nn.Module) -> Iterator[tuple[str, nn.Module]]:
    """Named children, with lists of composite modules (stages, MVT layers) opened one level."""
    for name, child in module.named_children():
        if isinstance(child, nn.ModuleList) and any(next(item.children(), None) for item in child):
            for index, item in enumerate(child):
                for sub, grandchild in item.named_children():
                    yield f"{name}.{index}.{sub}", grandchild
        else:
            yield name, child


def parameter_table(model: nn.Module) -> list[tuple[str, int]]:
    """(name, parameters) rows: each top-level component, then its subcomponents indented, then the total."""
    rows = []
    for name, component in model.named_children():
        if not count_parameters(component):
            continue  # e.g. the input normalisation: constants only
        rows.append((name, count_parameters(component)))
        rows.extend((f"  {sub}", count_parameters(m)) for sub, m in _subcomponents(component))
    rows.append(("total", count_parameters(model)))
    return rows


def format_table(rows: Sequence[tuple[str, int]]) -> str:
    """The rows as aligned text, counts with thousands separators."""
    width = max(len(name) for name, _ in rows)
    return "\n".join(f"{name:<{width}}  {count:>12,}" for name, count in rows)


def preset_parameter_table(name: str) -> list[tuple[str, int]]:
    """:func:`parameter_table` of the model preset ``name``, built on the meta device (shapes only: instant)."""
    with torch.device("meta"):
        return parameter_table(build_model(name))
