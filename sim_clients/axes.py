"""The paper's axes of the paired benchmark, the training tasks' first: our world's cells and
LIBERO's are both reported on them."""

AXES = ("Orig", "Target Region", "Target Object", "Unseen Object", "Task Scene")
