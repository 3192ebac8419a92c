"""Does a LAT give the same motion the same code across embodiments? Metrics on labelled pairs."""

from __future__ import annotations

from collections import Counter

import numpy as np
import torch


@torch.no_grad()
def encode_pairs(model, data: dict, batch_size: int = 128) -> np.ndarray:
    """data: frame_t / frame_tH [n,3,H,W] (numpy or torch) -> codes int64 [n, l_z]"""
    model.eval()
    out = []
    for s in range(0, len(data["frame_t"]), batch_size):
        a = torch.as_tensor(data["frame_t"][s : s + batch_size])
        b = torch.as_tensor(data["frame_tH"][s : s + batch_size])
        out.append(model.encode(a, b).cpu().numpy())
    return np.concatenate(out)


def _nb_fit(codes: np.ndarray, motion: np.ndarray, K: int, C: int) -> np.ndarray:
    """Per token position, log p(motion | code) with add-one smoothing -> [l_z, K, C]"""
    cnt = np.ones((codes.shape[1], K, C))
    for j in range(codes.shape[1]):
        np.add.at(cnt[j], (codes[:, j], motion), 1.0)
    return np.log(cnt / cnt.sum(-1, keepdims=True))


def transfer_accuracy(codes: np.ndarray, motion: np.ndarray, emb: np.ndarray, K: int, num_motions: int) -> dict:
    """Fit code -> motion on one embodiment, test on the other (both ways, averaged).

    ``cross_embodiment_acc``: naive-Bayes vote over the l_z token positions; ``tuple_acc``: majority motion of the
    exact code tuple (unseen tuples count as wrong). Chance = 1 / num_motions. Also the within-embodiment purity of
    tuples (``tuple_purity``) and the fraction of motions whose modal tuple is the same in both embodiments.
    """
    embs = np.unique(emb)
    if len(embs) < 2:
        raise ValueError("transfer_accuracy needs pairs from two embodiments")
    nb, tup = [], []
    for a, b in ((embs[0], embs[1]), (embs[1], embs[0])):
        fa, fb = emb == a, emb == b
        logp = _nb_fit(codes[fa], motion[fa], K, num_motions)  # [l_z, K, C]
        score = sum(logp[j][codes[fb, j]] for j in range(codes.shape[1]))  # [n_b, C]
        nb.append(float((score.argmax(-1) == motion[fb]).mean()))
        table: dict[tuple, Counter] = {}
        for c, mo in zip(map(tuple, codes[fa]), motion[fa]):
            table.setdefault(c, Counter())[mo] += 1
        pred = [table[c].most_common(1)[0][0] if c in table else -1 for c in map(tuple, codes[fb])]
        tup.append(float((np.asarray(pred) == motion[fb]).mean()))
    purity = []
    modal = {}
    for e in embs[:2]:
        f = emb == e
        table = {}
        for c, mo in zip(map(tuple, codes[f]), motion[f]):
            table.setdefault(c, Counter())[mo] += 1
        purity.append(sum(cn.most_common(1)[0][1] for cn in table.values()) / max(1, f.sum()))
        modal[e] = {
            mo: Counter(map(tuple, codes[f & (motion == mo)])).most_common(1)[0][0] for mo in np.unique(motion[f])
        }
    agree = np.mean([modal[embs[0]].get(mo) == modal[embs[1]].get(mo) for mo in range(num_motions)])
    return {
        "cross_embodiment_acc": float(np.mean(nb)),
        "tuple_acc": float(np.mean(tup)),
        "tuple_purity": float(np.mean(purity)),
        "modal_agreement": float(agree),
        "chance": 1.0 / num_motions,
    }
