"""The extended vocabulary of the policy's backbone (paper Sec. III-B).

Layout of the special-token embedding table (ids are offsets into it)::

    [0, K)                      LACT_1..LACT_K       latent action codes (teacher-forced inputs of the AR variant)
    [K, K+MAX_N)                START_LACT_1..MAX_N  "a block of n latent action queries follows"
    [K+MAX_N, K+2*MAX_N)        START_ACT_1..MAX_N   "a block of n robot action queries follows"
    K+2*MAX_N                   LACT_Q               latent action query (parallel block content: empty)
    K+2*MAX_N+1                 ACT_Q                robot action query (parallel block content: empty)
    K+2*MAX_N+2                 EOP                  end of prefix: its output predicts the first START token
    K+2*MAX_N+3                 SEP_OBS              separates demo from agent tokens (a segment marker)
    K+2*MAX_N+4                 LOC                  marks the temporal localization sequence

The START classification is over the 2*MAX_N START entries (``start_class``), so one head decides both the kind
of the next block and its length n.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Vocab:
    K: int  # codebook size
    max_n: int  # MAX_N

    def lact(self, code: int) -> int:
        return code

    @property
    def start_base(self) -> int:
        return self.K

    def start_lact(self, n: int) -> int:
        """Embedding id of START_LACT_n, n in 1..MAX_N."""
        self._check_n(n)
        return self.K + n - 1

    def start_act(self, n: int) -> int:
        """Embedding id of START_ACT_n, n in 1..MAX_N."""
        self._check_n(n)
        return self.K + self.max_n + n - 1

    @property
    def lact_q(self) -> int:
        return self.K + 2 * self.max_n

    @property
    def act_q(self) -> int:
        return self.lact_q + 1

    @property
    def eop(self) -> int:
        return self.lact_q + 2

    @property
    def sep_obs(self) -> int:
        return self.lact_q + 3

    @property
    def loc(self) -> int:
        return self.lact_q + 4

    @property
    def size(self) -> int:
        return self.lact_q + 5

    @property
    def num_start_classes(self) -> int:
        return 2 * self.max_n

    def start_class(self, kind: str, n: int) -> int:
        """Class index (0..2*MAX_N-1) of START_<kind>_n for the START head; kind 'lact' or 'act'."""
        self._check_n(n)
        return (n - 1) if kind == "lact" else (self.max_n + n - 1)

    def decode_start_class(self, c: int) -> tuple[str, int]:
        """Inverse of start_class -> (kind, n)."""
        return ("lact", c + 1) if c < self.max_n else ("act", c - self.max_n + 1)

    def _check_n(self, n: int) -> None:
        if not 1 <= n <= self.max_n:
            raise ValueError(f"block length n must be in 1..{self.max_n}, got {n}")
