"""The hub's solver library: the merge math of the CM paper, importing neither the hub's
service nor the agent.

problem (single-map and merged problems, residuals and Jacobians), bls (Gauss-Newton
single-map and merged BLS, eqs 22-24), cm (the constrained CM solve, Theorem 2), sparsify
(common-feature sparsification, §V-D), sparse_chol and reach_solve (CHOLMOD factors and
K_jᵀK_j on the elimination-tree reach), budget (the §V-C4 cost model), imu_preint (IMU
preintegration between keyframes), spanning_tree (4-dof initialization and the maximum
spanning tree, §V-B), common_features (descriptor matching across agents).
"""
