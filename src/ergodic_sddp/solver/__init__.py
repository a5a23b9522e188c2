"""The S-DDP / DDP solver: result types, the compiled iteration loop and its driver, the backward
passes, the box QP for control limits, the descent direction, line search, regularization,
stopping rule, small linear algebra, and the one file format of a Solution."""
