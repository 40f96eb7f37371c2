"""Which marker label plays which role (corpus.toml ``[markers]``): the one check of the roles.

``load_corpus`` checks a corpus.toml's roles with :meth:`MarkerRoles.from_mapping` when it is
read, and the marker cleaning (``talkface.features.optical``) takes a :class:`MarkerRoles`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from talkface.errors import DataError, ParameterError


def _names(value: object, key: str) -> tuple[str, ...]:
    if isinstance(value, str):
        return (value,)
    if not isinstance(value, Sequence) or not all(isinstance(v, str) for v in value):
        raise ParameterError(f"marker role {key!r} must be a label or a list of labels; "
                             f"got {value!r}")
    return tuple(value)


@dataclass(frozen=True)
class MarkerRoles:
    """Which marker label plays which role in preprocessing.

    Attributes
    ----------
    labels : tuple of str, length M
        The labels in the order of the marker axis of the arrays they describe.
    head_reference : tuple of str, at least 3
        Markers rigid on the skull; their fit to the neutral face defines the head motion.
    nose_ridge : str or None
        Dropped after head-motion compensation (the paper, Sec. 4.1).
    head_size_pair : tuple of (str, str)
        Two skull markers whose distance measures the head size.
    eyebrows : tuple of str
        Markers that move on their own, not with speech; excluded from the features.
    lips : tuple of str
        Lip markers (informational; used by evaluation, not by preprocessing).
    """

    labels: tuple[str, ...]
    head_reference: tuple[str, ...]
    nose_ridge: str | None
    head_size_pair: tuple[str, str]
    eyebrows: tuple[str, ...] = ()
    lips: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        labels = tuple(self.labels)
        object.__setattr__(self, "labels", labels)
        for name in ("head_reference", "head_size_pair", "eyebrows", "lips"):
            object.__setattr__(self, name, _names(getattr(self, name), name))
        if len(set(labels)) != len(labels):
            dup = sorted({x for x in labels if labels.count(x) > 1})
            raise ParameterError(f"marker labels must be unique; repeated: {dup}")
        known = set(labels)
        roles = {"head_reference": self.head_reference, "head_size_pair": self.head_size_pair,
                 "eyebrows": self.eyebrows, "lips": self.lips,
                 "nose_ridge": () if self.nose_ridge is None else (self.nose_ridge,)}
        for key, names in roles.items():
            missing = [n for n in names if n not in known]
            if missing:
                raise ParameterError(f"marker role {key!r} names {missing}, not among the "
                                     f"labels {list(labels)}")
        if len(set(self.head_reference)) < 3:
            raise ParameterError("head_reference must name at least 3 distinct markers (a rigid "
                                 f"fit needs 3); got {list(self.head_reference)}")
        if len(self.head_size_pair) != 2 or self.head_size_pair[0] == self.head_size_pair[1]:
            raise ParameterError("head_size_pair must name 2 distinct markers; got "
                                 f"{list(self.head_size_pair)}")
        if set(self.eyebrows) & set(self.head_reference):
            raise ParameterError("a marker cannot be both an eyebrow and a head reference")

    @classmethod
    def from_mapping(
        cls,
        mapping: Mapping[str, Any],
        *,
        labels: Sequence[str] | None = None,
        source: str | Path | None = None,
    ) -> MarkerRoles:
        """Build the roles from a corpus.toml ``[markers]`` table.

        Parameters
        ----------
        mapping : mapping
            Keys ``head_reference``, ``nose_ridge``, ``head_size_pair``, optional ``eyebrows``,
            ``lips`` and (unless ``labels`` is given) ``labels``; other keys are ignored.
        labels : sequence of str, optional
            The labels of the file the roles will be applied to (its marker order); default
            ``mapping["labels"]``.
        source : str or Path, optional
            Named in the error message (e.g. the corpus.toml path).

        Raises
        ------
        DataError
            A required key is absent or a role names an unknown label.
        """
        try:
            labs = mapping["labels"] if labels is None else labels
            return cls(
                labels=tuple(labs),
                head_reference=_names(mapping["head_reference"], "head_reference"),
                nose_ridge=mapping.get("nose_ridge"),
                head_size_pair=_names(mapping["head_size_pair"], "head_size_pair"),  # type: ignore[arg-type]
                eyebrows=_names(mapping.get("eyebrows", ()), "eyebrows"),
                lips=_names(mapping.get("lips", ()), "lips"),
            )
        except KeyError as exc:
            raise DataError(source, f"marker roles: missing key {exc.args[0]!r}") from None
        except ParameterError as exc:
            raise DataError(source, f"marker roles: {exc}") from None

    def index(self, names: Sequence[str]) -> list[int]:
        """Positions of ``names`` on the marker axis."""
        return [self.labels.index(n) for n in names]
