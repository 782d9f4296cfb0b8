"""The registry: one canonical name per observer, with the command line's aliases."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from impep.models.errors import ConfigError
from impep.models.observers.bistable import BistableCoherenceObserver
from impep.models.observers.direction import AudioVisualDirectionObserver
from impep.models.observers.parameters import AudioVisualDirectionParams, BistableCoherenceParams


# --------------------------------------------------------------------------------------------
# The registry: one canonical name per observer
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ObserverKind:
    """A simulated observer as impep names it everywhere.

    Attributes
    ----------
    name : str
        The canonical name: the ``[simulation] observer`` of protocol files, the ``observer``
        column of ``participants.tsv``, the key of :data:`OBSERVER_KINDS`.
    observer : type
        The observer class.
    params : type
        Its parameter class.
    aliases : tuple of str
        Short names the command line also accepts (``impep fit observer --model``).
    """

    name: str
    observer: type
    params: type
    aliases: tuple[str, ...] = ()


#: Every simulated observer, by canonical name.
OBSERVER_KINDS: Mapping[str, ObserverKind] = {
    kind.name: kind for kind in (
        ObserverKind("bistable-coherence", BistableCoherenceObserver, BistableCoherenceParams,
                     aliases=("bistable",)),
        ObserverKind("audio-visual-direction", AudioVisualDirectionObserver,
                     AudioVisualDirectionParams, aliases=("audiovisual",)),
    )
}


def observer_kind(name_or_class: Any) -> ObserverKind:
    """The :class:`ObserverKind` of a canonical name, an alias, an observer class or instance.

    Raises
    ------
    ConfigError
        For a name or class that is not a registered observer (the message lists the names).

    Examples
    --------
    >>> observer_kind("audiovisual").name
    'audio-visual-direction'
    >>> observer_kind(BistableCoherenceObserver).aliases
    ('bistable',)
    >>> observer_kind("bistable-coherence") is observer_kind("bistable")
    True
    """
    for kind in OBSERVER_KINDS.values():
        if isinstance(name_or_class, str):
            if name_or_class == kind.name or name_or_class in kind.aliases:
                return kind
        else:
            cls = name_or_class if isinstance(name_or_class, type) else type(name_or_class)
            if issubclass(cls, kind.observer):
                return kind
    known = ", ".join(f"{k.name} (or {', '.join(k.aliases)})" for k in OBSERVER_KINDS.values())
    raise ConfigError(f"unknown observer {name_or_class!r}; known: {known}")
