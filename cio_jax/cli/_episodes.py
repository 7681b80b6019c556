"""``--episodes SEL``: a selection of a log's episodes, checked against the file's size."""

from __future__ import annotations

from cio_jax.cli._numbers import OptionTypeError, bad
from cio_jax.errors import CLIError


class EpisodeSelection:
    """A selection of a log's episodes: ``N`` (episode N), ``A:B`` (A..B-1; either end
    may be left out), or ``i,j,k``.  Indices are >= 0 and count from the file's first
    episode.  ``resolve(n)`` checks it against a file of n episodes."""

    def __init__(self, text: str, start=None, stop=None, items=None):
        self.text, self.start, self.stop, self.items = text, start, stop, items

    def __repr__(self):
        return f"EpisodeSelection({self.text!r})"

    def __str__(self):
        return self.text

    def as_read_arg(self):
        """What ``cio_jax.io.read_log(path, episodes=...)`` takes (before the size is known).

        Returns:
            A slice, or a list of indices.
        """
        return slice(self.start, self.stop) if self.items is None else list(self.items)

    def resolve(self, n: int, flag: str = "--episodes"):
        """The selection checked against a file of ``n`` episodes.

        Args:
            n: the episodes in the file.
            flag: the option named in an error.

        Returns:
            A slice, or a list of indices, valid for the file.

        Raises:
            CLIError: the selection reaches beyond the file.
        """
        if self.items is not None:
            bad_items = [i for i in self.items if i >= n]
            if bad_items:
                raise CLIError(f"{flag}: episode {bad_items[0]} out of range (the file has {n} episode(s): 0..{n - 1})")
            return list(self.items)
        start = self.start or 0
        stop = n if self.stop is None else self.stop
        if start >= n:
            raise CLIError(f"{flag}: {self.text!r} starts at episode {start}; the file has {n} episode(s): 0..{n - 1}")
        return slice(start, min(stop, n))


def episodes(text) -> EpisodeSelection:
    """The option kind of ``--episodes``: "N", "A:B", "A:", ":B" or "i,j,k" (indices >= 0)."""
    want = "an episode selection N, A:B, A:, :B or i,j,k (indices >= 0)"
    s = str(text).strip()
    try:
        if ":" in s:
            parts = s.split(":")
            if len(parts) != 2:
                raise ValueError
            a = int(parts[0]) if parts[0].strip() else None
            b = int(parts[1]) if parts[1].strip() else None
            if (a is not None and a < 0) or (b is not None and b < 0):
                raise ValueError
            if b is not None and b <= (a or 0):
                raise OptionTypeError(f"expected a non-empty range A:B with A < B, got {text!r}")
            return EpisodeSelection(s, start=a, stop=b)
        items = [int(x) for x in s.split(",")]
        if not items or any(i < 0 for i in items):
            raise ValueError
        return EpisodeSelection(s, items=tuple(items))
    except ValueError:
        raise bad(want, text) from None
