"""The studio's request bodies (pydantic): types are checked here, rules in the engine.

Lengths are millimetres. A JSON `true` is not a length, nor is a string: lengths are strict
numbers (ints or floats); whether they are finite and positive is the engine's rule
(`crowdface.edit.checked_length`), so the CLI, scripts and the studio share it.
"""

from __future__ import annotations

from typing import Annotated, Literal, Optional, Union

from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictFloat, StrictInt, model_validator

# Numbers JSON can carry but a float cannot (a 400-digit integer) are refused here.
Length = Annotated[Union[StrictInt, StrictFloat], Field(ge=-1e300, le=1e300)]  # mm


class Body(BaseModel):
    model_config = ConfigDict(extra="forbid")


class CrowdRequest(Body):
    name: str
    size: Length  # whole members: checked beside the other rules, so the form shows every error at once
    female: Length = 50.0  # percent
    mix: dict[str, Length]  # percent per population id
    sampler: Literal["gaussian", "thesis"] = "gaussian"
    truncate: Length = 3.0  # SD: the gaussian sampler's truncation
    asymmetry: Length = 1.0  # 0 (none) to 1 (the thesis's +/- 5 % per region)
    nuance: Length = 1.0  # the shape between landmarks: 0 (none) to 1 (the default)
    # Off: every member's face at its population's mean for its sex and age (thesis Fig. E.1).
    randomize_faces: StrictBool = True
    # Skin and iris colours (appearance.Palette's JSON, checked there), e.g. one population's
    # own skin tones: {"populations": {"3dfn-eur": {"skin": ["#f6ede4", ...]}}}.
    palette: Optional[dict] = None
    ages: str = ""  # whole years FROM-TO (anthropometry.ages.parse_ages); empty: each population's own adults
    solver: Literal["joint", "thesis"] = "joint"
    seed: Annotated[StrictInt, Field(ge=0, lt=2**63)] = 0  # numpy's SeedSequence takes non-negative seeds


class ValuesRequest(Body):
    values: dict[str, Length]
    # Saves are limited to the plausible range (edit.PLAUSIBLE_SD of the member's norms) unless
    # the artist asks for the extreme on purpose.
    allow_extreme: StrictBool = False


class ResetRequest(Body):
    ids: Optional[list[str]] = None


class RerollRequest(Body):
    locked: list[str] = []


class LandmarkRequest(Body):
    landmark: str
    position: Annotated[list[Length], Field(min_length=3, max_length=3)]


class DirectionRequest(Body):
    measures: Annotated[list[str], Field(min_length=1)]
    values: dict[str, Length] = {}


Position = Annotated[list[Length], Field(min_length=3, max_length=3)]  # x, y, z in mm


class ImportRequest(Body):
    """A member made from measured values or from landmark positions (mm), one or the other;
    what is missing is filled in from the member's population (`crowdface member import`)."""
    measurements_mm: Optional[dict[str, Length]] = None
    landmarks_mm: Optional[dict[str, Position]] = None
    align: bool = True  # landmarks in any frame, moved rigidly onto the population's mean face
    allow_extreme: StrictBool = False  # measurements beyond edit.PLAUSIBLE_SD SD are kept, not limited

    @model_validator(mode="after")
    def one_kind(self) -> "ImportRequest":
        if (self.measurements_mm is None) == (self.landmarks_mm is None):
            raise ValueError("give measurements_mm or landmarks_mm (one of them)")
        return self


GalleryLevel = Annotated[int, Field(ge=0, le=2)]  # a gallery's level of detail (exchange.topology.LOD_RATIOS)
MemberFormat = Literal["obj", "glb", "usd"]  # the formats of files per member (pipeline.MEMBER_FORMATS)


class ExportRequest(Body):
    formats: Annotated[list[MemberFormat], Field(min_length=1)] = ["obj", "glb"]


FIELD_MESSAGES = {
    "name": "the crowd needs a name",
    "size": "the size must be a whole number of members",
    "female": "the share of women must be a number (percent)",
    "mix": "each population share must be a number (percent)",
    "sampler": "the sampler is gaussian or thesis",
    "truncate": "the truncation must be a number of SDs",
    "asymmetry": "the asymmetry must be a number from 0 to 1",
    "nuance": "the nuance must be a number from 0 to 1",
    "randomize_faces": "randomize facial measures is on (true) or off (false)",
    "palette": "the palette must be an object of skin and iris colour lists",
    "ages": "the ages must be whole years FROM-TO, such as 30-50",
    "solver": "the solver is joint or thesis",
    "seed": "the seed must be a whole number, 0 or more",
    "formats": "choose at least one format: obj, glb, usd",
    "lod": "the gallery's level of detail is 0 (full), 1 (30 %) or 2 (10 % of the triangles)",
    "format": "the format is glb, obj or usd",
    "measure": "name a measure: a face measurement id (such as n-gn) or a body measure id (such as stature)",
    "sampled": "sampled is true or false",
    "values": "each value must be a number: millimetres, or kilograms for weight",
    "allow_extreme": "allow_extreme is true or false",
    "position": "the position must be three numbers in mm",
    "measurements_mm": "each measurement must be a number in mm",
    "landmarks_mm": "each landmark must be three numbers (x, y, z) in mm",
}


KEYED_FIELDS = ("values", "mix", "measurements_mm", "landmarks_mm")


def field_errors(errors: list[dict]) -> dict[str, str]:
    """pydantic's errors as one message per top-level field (of the body or the query), in the
    studio's words."""
    out: dict[str, str] = {}
    for error in errors:
        loc = [str(part) for part in error.get("loc", ()) if part not in ("body", "query")]
        field = loc[0] if loc else "body"
        # The key inside a mapping names the culprit; what follows it is pydantic's own
        # (the union member it tried, an index into a position).
        detail = loc[1] if len(loc) > 1 and field in KEYED_FIELDS else ""
        message = FIELD_MESSAGES.get(field, str(error.get("msg", "invalid value")).removeprefix("Value error, "))
        out.setdefault(field, f"{message} ({detail})" if detail else message)
    return out
