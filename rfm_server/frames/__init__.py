"""The frame core (layer 1): errors, units, rotations, state transforms, motion models, the tree.

Pure Python and numpy; imports nothing of the rest of the project.
"""
