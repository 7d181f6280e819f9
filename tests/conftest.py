import os
import sys

# make tests/helpers/ importable as `helpers`
sys.path.insert(0, os.path.dirname(__file__))
