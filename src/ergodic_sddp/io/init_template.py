"""The file that ``ergodic-sddp init`` writes: the paper's robot, noise and map, commented, ready to run.

Every key it shows (set or in a comment) is one the schema accepts (tests/test_user_inputs.py).
"""

EXAMPLE = """\
# ergodic-sddp problem file: the robot, noise and map of the paper's §IV (De La Torre et al.), with
# weights balanced for the map (not the study's numbers: `ergodic-sddp reproduce` runs those). To run:
#     ergodic-sddp solve problem.toml --out solution/ --rollouts 200
# Edit the map ([domain], [density]) and the robot; the weights q, qf follow from them (below).
# Every section and key is described in `ergodic-sddp solve --help`.

[domain]
lengths = [10.0, 10.0]   # the box [0, L1] x [0, L2]
K = 8                    # Fourier modes 0..K per dimension ((K+1)^2 = 81 here); K >= L_max / (the smallest
                         # feature's width): 10 / 1.18 for the Gaussian below
weights = "sobolev"      # Lambda_k: "sobolev" (1+|k|^2)^-s, or "paper" 1/(1+|k|^s)
# The Fourier normaliser h_k: "orthonormal" (the default) or "area" (h_k = |M|, the paper's).
# With the default weights below the choice hardly matters; with fixed q, qf it sets how much
# the ergodic cost weighs against R. See docs/decisions.md.
normalization = "orthonormal"

[density]                # the information map phi, renormalized on the domain
type = "gaussian"        # "gaussian" | "mixture" | "image" | "uniform"
mean = [5.0, 5.0]
cov = [[0.25, 0.0], [0.0, 0.25]]   # standard deviation 0.5
# type = "image"; file = "map.png"; blur = 0.2     (brighter = more information)

[dynamics]
model = "unicycle"       # state [X, Y, V, theta], input [u1, u2] (eqs. 24-27)
# model = "double_integrator"; dim = 2; kind = "state"     # or "my_package.robots:my_robot"

[noise]
sigma = 0.3              # noise intensity sigma_s
reading = "brownian"     # "brownian" (eq. 1) or "per-step" (omega ~ N(0, sigma^2) per step)

[cost]
# q, qf: running and terminal weights of the ergodic cost (21). Left out, they are balanced for
# this map and horizon: q = 2000 / (e0 T^3), qf = 2000 / (e0 T^2), e0 = the ergodic metric (14)
# of a sensor that never moves, averaged over the domain (docs/problems.md, "Weights that cover your map").
# The paper's own weights (its numbers: ergodic cost (21) ~0.22, closed-loop cost ~0.40 at sigma 0) are
# q = 100.0 and qf = 1000.0 with normalization = "area"; they are too weak for larger maps.
# q = 100.0
# qf = 1000.0
R = [0.1, 0.1]           # control weight (diagonal, or a full matrix)
boundary = 100.0         # penalty on leaving the domain (0 = the paper's cost exactly)

[horizon]
T = 10.0                 # seconds: long enough to pass over every feature of the map about 4 times,
                         # T >= 4 (A / w + E) / speed (docs/problems.md); `ergodic-sddp check` says when not
dt = 0.01                # time step
# speed = 1.0            # the robot's typical speed (domain units per second) the horizon advice assumes

[initial]
x0 = [8.0, 8.0, 0.0, 1.5707963267948966]

[solver]
method = "sddp"          # "sddp" or "ddp"
max_iterations = 1000
tolerance = 1e-6         # relative change of the expected-cost merit
hessian = "exact"   # the Hessian of the steps ("gauss-newton": the paper's eq. 4); the answer is the same
guess = [0.05, 0.1]      # constant initial input (u = 0 would leave V = 0 where the gradient vanishes)
"""
