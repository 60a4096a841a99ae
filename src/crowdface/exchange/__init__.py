"""Stage 3, exchange: what leaves crowdface as files (OBJ in mm, glTF in metres, PNG renders),
the topology every export shares, and atomic writes."""
