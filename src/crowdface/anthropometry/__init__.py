"""Stage 1, anthropometry: the measurement set, population norms, and the samplers that give
each member sex, population and measurements (mm)."""
