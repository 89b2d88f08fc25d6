"""Common features between agents: pairwise 4-dof alignment with RANSAC (CM §V-B1) and
the maximum spanning tree over the agent graph (§V-B2) -> the "Initialization" solve.

Agents without (usable) common features end up in components of their own: reported,
never an error.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree

from zenvio.geometry.align4dof import Align4DofOptions, Alignment4Dof, ransac_align_4dof, yaw_matrix
from zenvio.hub.solver.problem import AgentMap, CommonFeatures, Transforms


@dataclass
class Initialization:
    """Result of ``initialize_transforms``.

    common: the matches kept (RANSAC inliers of tree edges' pairs, and of other pairs
    checked against the tree); components: list of agent-index lists (root first);
    tau: one Transforms per component (indexed by position in the component);
    pairs: {(a, b): Alignment4Dof}; edges: MST edges (a, b, weight); report: JSON-able.
    """

    common: CommonFeatures
    components: list
    tau: list
    pairs: dict
    edges: list
    report: dict = field(default_factory=dict)


def initialize_transforms(
    maps: list[AgentMap], common: CommonFeatures, rng: np.random.Generator,
    options: Align4DofOptions | None = None,
) -> Initialization:
    """Pairwise RANSAC 4-dof alignment on common features, MST on inlier counts, chains."""
    N = len(maps)
    pts = [m.features_in_G() for m in maps]
    pairs: dict = {}
    keep = np.zeros(len(common), bool)
    W = np.zeros((N, N))
    degenerate = []
    for a in range(N):
        for b in range(N):
            sel = np.flatnonzero((common.agent_a == a) & (common.agent_b == b))
            if a == b or len(sel) == 0:
                continue
            res = ransac_align_4dof(pts[a][common.feat_a[sel]], pts[b][common.feat_b[sel]], rng, options)
            pairs[(a, b)] = res
            if res.ok:
                keep[sel[res.inliers]] = True
                W[a, b] = W[b, a] = W[a, b] + res.inliers.sum()
            else:
                degenerate.append({"agents": [a, b], "matches": int(len(sel)), "reason": res.degenerate})
    mst = minimum_spanning_tree(sp.csr_matrix(-W)).tocoo()  # maximum spanning tree
    T = sp.coo_matrix((np.ones(len(mst.data)), (mst.row, mst.col)), shape=(N, N))
    T = ((T + T.T) > 0).astype(float)
    n_comp, labels = connected_components(T, directed=False)
    components, taus, edges = [], [], []
    for r, c, w in zip(mst.row, mst.col, mst.data):
        edges.append((int(r), int(c), float(-w)))
    for ci in range(n_comp):
        members = np.flatnonzero(labels == ci)
        root = int(members.min())
        order, pred = breadth_first_order(T, root, directed=False)
        comp = [root] + [int(x) for x in order if x != root]
        local = {a: i for i, a in enumerate(comp)}
        yaw = np.zeros(len(comp))
        t = np.zeros((len(comp), 3))
        for a in order:
            if a == root:
                continue
            p = pred[a]
            # T_{a->p}: x_p = R x_a + t from the pair's alignment (in either direction)
            if (p, a) in pairs and pairs[(p, a)].ok:
                al: Alignment4Dof = pairs[(p, a)]
                th, tr = al.theta, al.p_G2inG1
            else:
                al = pairs[(a, p)]
                th = -al.theta
                tr = -yaw_matrix(th) @ al.p_G2inG1
            ip = local[p]
            # compose: x_root = R_p (R x_a + t) + t_p
            yaw[local[a]] = yaw[ip] + th
            t[local[a]] = yaw_matrix(yaw[ip]) @ tr + t[ip]
        has = np.ones(len(comp), bool)
        has[0] = False
        components.append(comp)
        taus.append(Transforms(yaw, t, has))
    # keep only matches whose two agents are in one component
    same = labels[common.agent_a] == labels[common.agent_b]
    kept = common.subset(keep & same)
    report = {
        "components": [list(map(int, c)) for c in components],
        "separate_agents": [int(c[0]) for c in components if len(c) == 1],
        "tree_edges": [{"agents": [a, b], "common_features": int(w)} for a, b, w in edges],
        "degenerate_pairs": degenerate,
        "matches_in": int(len(common)),
        "matches_kept": int(len(kept)),
    }
    return Initialization(kept, components, taus, pairs, edges, report)


def component_problem(maps: list[AgentMap], common: CommonFeatures, comp: list):
    """Sub-problem of one component: (maps in comp order, common with local indices)."""
    local = -np.ones(len(maps), int)
    local[comp] = np.arange(len(comp))
    sel = (local[common.agent_a] >= 0) & (local[common.agent_b] >= 0)
    c = common.subset(sel)
    return [maps[a] for a in comp], CommonFeatures(local[c.agent_a], c.feat_a, local[c.agent_b], c.feat_b)
