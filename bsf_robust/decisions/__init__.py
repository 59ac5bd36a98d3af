"""The decision layer (SPEC sections 7-9): the optimal control problems (``control``),
scenario plans with their out-of-sample validation (``planning``), evaluation, operations
(cycle length, rooms, feed), the posterior update of a running cage (``replan``) and
closed-loop studies. Builds on the model and inference layers."""
