"""`crowdface report`: accuracy, fidelity, plausibility and diversity of a crowd (analysis),
written as plots, markdown, JSON and HTML (pages)."""
