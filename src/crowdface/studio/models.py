"""The studio's request bodies (pydantic): types are checked here, rules in the engine.

Lengths are millimetres. A JSON `true` is not a length, nor is a string: lengths are strict
numbers (ints or floats); whether they are finite and positive is the engine's rule
(`crowdface.edit.checked_length`), so the CLI, scripts and the studio share it.
"""

from __future__ import annotations

from typing import Annotated, Literal, Optional, Union

from pydantic import BaseModel, ConfigDict, Field, StrictFloat, StrictInt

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
    seed: Annotated[StrictInt, Field(ge=0, lt=2**63)] = 0  # numpy's SeedSequence takes non-negative seeds


class ValuesRequest(Body):
    values: dict[str, Length]
    # Saves are limited to the plausible range (edit.PLAUSIBLE_SD of the member's norms) unless
    # the artist asks for the extreme on purpose.
    allow_extreme: bool = False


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


class ExportRequest(Body):
    formats: Annotated[list[Literal["obj", "glb"]], Field(min_length=1)] = ["obj", "glb"]


FIELD_MESSAGES = {
    "name": "the crowd needs a name",
    "size": "the size must be a whole number of members",
    "female": "the share of women must be a number (percent)",
    "mix": "each population share must be a number (percent)",
    "sampler": "the sampler is gaussian or thesis",
    "seed": "the seed must be a whole number, 0 or more",
    "formats": "choose at least one format: obj, glb",
    "values": "each value must be a number in mm",
    "position": "the position must be three numbers in mm",
}


def field_errors(errors: list[dict]) -> dict[str, str]:
    """pydantic's errors as one message per top-level field, in the studio's words."""
    out: dict[str, str] = {}
    for error in errors:
        loc = [str(part) for part in error.get("loc", ()) if part != "body"]
        field = loc[0] if loc else "body"
        detail = ".".join(loc[1:])
        message = FIELD_MESSAGES.get(field, error.get("msg", "invalid value"))
        out.setdefault(field, f"{message} ({detail})" if detail and field in ("values", "mix") else message)
    return out
