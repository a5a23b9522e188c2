"""The file that ``ergodic-sddp init`` writes: the paper's problem, commented, ready to run.

Every key it shows (set or in a comment) is one the schema accepts (tests/test_user_inputs.py).
"""

EXAMPLE = """\
# ergodic-sddp problem file: the paper's §IV problem (De La Torre et al.), ready to run:
#     ergodic-sddp solve problem.toml --out solution/ --rollouts 200
# Every section and key is described in `ergodic-sddp solve --help`.

[domain]
lengths = [10.0, 10.0]   # the box [0, L1] x [0, L2]
K = 8                    # Fourier modes 0..K per dimension ((K+1)^2 = 81 here)
weights = "sobolev"      # Lambda_k: "sobolev" (1+|k|^2)^-s, or "paper" 1/(1+|k|^s)
# The paper's convention: Fourier coefficients are averages over the domain (h_k = |M|).
# Only at this scale does this problem give the paper's numbers (metric ~0.22, cost ~0.40
# at sigma 0); "orthonormal" (the default when the key is left out) weighs the metric
# 100-400x more against R and gives another trajectory. See docs/decisions.md.
normalization = "area"   # "area" (h_k = |M|) or "orthonormal"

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
q = 100.0                # running weight of the ergodic metric (21)
qf = 1000.0              # terminal weight
R = [0.1, 0.1]           # control weight (diagonal, or a full matrix)
boundary = 100.0         # penalty on leaving the domain (0 = the paper's cost exactly)

[horizon]
T = 10.0                 # seconds
dt = 0.01                # time step

[initial]
x0 = [8.0, 8.0, 0.0, 1.5707963267948966]

[solver]
method = "sddp"          # "sddp" or "ddp"
max_iterations = 1000
tolerance = 1e-6         # relative change of the expected-cost merit
second_order = true      # convexified second-order terms (false: the paper's first-order eq. 4)
guess = [0.05, 0.1]      # constant initial input (u = 0 would leave V = 0 where the gradient vanishes)
"""
