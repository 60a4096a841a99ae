"""Stage 3, exchange: what leaves crowdface as files (OBJ in mm, glTF in metres, PNG renders)
and the topology every export shares."""
