"""The paper's tables as sweep rows, replicates and a user variant (distinajax.sweep)."""
