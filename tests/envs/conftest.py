import os
import sys

# Lets test modules share functions (e.g. the pendulum hand controller).
sys.path.insert(0, os.path.dirname(__file__))
