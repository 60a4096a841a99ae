"""crowdface: crowds of unique, believable 3D faces from craniofacial anthropometry.

Pipeline: population -> measurements -> landmarks -> mesh -> export.
Units: anthropometry in millimetres; glTF exports in metres, Y up.
"""

__version__ = "0.1.0"
