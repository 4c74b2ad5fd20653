"""``python -m experiments`` = ``python -m experiments.run``."""
import sys

from dmps_jax import configure_cpu_rounding
from experiments.run import main

configure_cpu_rounding()   # before the first JAX computation
sys.exit(main())
