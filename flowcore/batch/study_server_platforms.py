"""Recruitment platforms of a hosted study: what each one sends in the URL, how a finished or
screened-out participant is sent back, and the `platform:` section of a job's `study:` entry.

Platforms (their documented conventions):

- `prolific`: the study URL gets `PROLIFIC_PID`, `STUDY_ID`, `SESSION_ID`; a finished participant is
  sent to `https://app.prolific.com/submissions/complete?cc=<completion code>`; a screened-out one to
  the same address with the study's screen-out code (Prolific pays or returns as that code says).
- `mturk`: an ExternalQuestion HIT loads the page in a frame with `workerId`, `assignmentId`, `hitId`
  and `turkSubmitTo`; `assignmentId=ASSIGNMENT_ID_NOT_AVAILABLE` is a preview (nothing may start).
  The HIT is finished by POSTing a form with `assignmentId` to `<turkSubmitTo>/mturk/externalSubmit`;
  MTurk has no screen-out, so screened-out workers submit too with `outcome=screened_out` and the
  researcher decides in the requester interface. `turkSubmitTo` must be one of MTurk's two hosts
  (never an open redirect).
- `sona`: the study URL carries the SONA id in `id` (the survey code); the completion URL is the
  study's credit-granting URL from SONA with `{participant}` where the survey code goes.
- `link`: a plain link; an optional `pid` parameter names the participant; the completion URL (with
  `{participant}`) and/or a completion code are optional.

Returning participants (same platform id) get their own session back: mid-set they resume, after the
end they are sent to the same completion or screen-out target again (a lost redirect can be retried),
and they are never given a second set.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, Mapping
from urllib.parse import quote, urlencode, urlsplit

from pydantic import BaseModel, ConfigDict, Field, StrictStr, field_validator, model_validator

PLATFORMS = ("prolific", "mturk", "sona", "link")
PROLIFIC_COMPLETE = "https://app.prolific.com/submissions/complete"
MTURK_HOSTS = ("https://www.mturk.com", "https://workersandbox.mturk.com")
MTURK_PREVIEW = "ASSIGNMENT_ID_NOT_AVAILABLE"
#: URL parameters recorded per platform (anything else in the URL is ignored, never stored).
PARAMS = {
    "prolific": ("PROLIFIC_PID", "STUDY_ID", "SESSION_ID"),
    "mturk": ("workerId", "assignmentId", "hitId", "turkSubmitTo"),
    "sona": ("id",),
    "link": ("pid",),
}
#: The parameter that identifies a participant (None: the link platform may go without).
ID_PARAM = {"prolific": "PROLIFIC_PID", "mturk": "workerId", "sona": "id", "link": "pid"}
PARAM_RE = re.compile(r"^[A-Za-z0-9_.:@/+-]{1,128}$")  # platform ids and codes: no spaces, no markup
CODE_RE = r"^[A-Za-z0-9_-]{1,64}$"


def _check_url(url: str) -> str:
    parts = urlsplit(url)
    local = parts.hostname in ("127.0.0.1", "localhost", "::1")
    if parts.scheme != "https" and not (parts.scheme == "http" and local):
        raise ValueError(f"completion URL must be https:// (got {url!r})")
    if not parts.netloc:
        raise ValueError(f"completion URL has no host: {url!r}")
    return url


class StudyPlatform(BaseModel):
    """The `platform:` entry of a study (a bare name is short for {name: NAME})."""

    model_config = ConfigDict(extra="forbid")

    name: Literal["prolific", "mturk", "sona", "link"] = "link"
    completion_code: Annotated[StrictStr, Field(pattern=CODE_RE)] | None = None
    screen_out_code: Annotated[StrictStr, Field(pattern=CODE_RE)] | None = None
    completion_url: StrictStr | None = None  # sona / link: where finished participants go ({participant})
    screen_out_url: StrictStr | None = None  # sona / link: where screened-out participants go
    #: continue: failed attention checks only exclude in the analysis; screen_out: end with the
    #: platform's screen-out (checked when the set is finished, so no trial is revealed as a check).
    attention_fail: Literal["continue", "screen_out"] = "continue"

    @model_validator(mode="before")
    @classmethod
    def _from_name(cls, data: Any) -> Any:
        return {"name": data} if isinstance(data, str) else data

    @field_validator("completion_url", "screen_out_url")
    @classmethod
    def _url(cls, v: str | None) -> str | None:
        return None if v is None else _check_url(v)

    @model_validator(mode="after")
    def _needs(self) -> "StudyPlatform":
        if self.name == "prolific" and not self.completion_code:
            raise ValueError("platform prolific needs completion_code (from the study's Prolific page)")
        if self.name == "sona" and not self.completion_url:
            raise ValueError("platform sona needs completion_url (SONA's credit URL, with {participant} "
                             "where the survey code goes)")
        if self.attention_fail == "screen_out" and self.name == "prolific" and not self.screen_out_code:
            raise ValueError("attention_fail: screen_out on prolific needs screen_out_code")
        return self


@dataclass
class Arrival:
    """What the URL of an arriving participant says: platform id (None: anonymous link), the recorded
    parameters, and whether it is an MTurk preview."""

    platform_id: str | None
    params: dict[str, str]
    preview: bool = False


class PlatformError(ValueError):
    """The URL parameters do not fit the platform (the participant page shows the message)."""


def read_arrival(platform: StudyPlatform, query: Mapping[str, Any]) -> Arrival:
    """Pick the platform's parameters out of `query` (strings, checked against PARAM_RE)."""
    params: dict[str, str] = {}
    for name in PARAMS[platform.name]:
        v = query.get(name)
        if v is None or v == "":
            continue
        if not isinstance(v, str) or not PARAM_RE.match(v):
            raise PlatformError(f"URL parameter {name} is not a valid value")
        params[name] = v
    pid = params.get(ID_PARAM[platform.name])
    if platform.name == "mturk":
        if params.get("assignmentId") == MTURK_PREVIEW:
            return Arrival(None, params, preview=True)
        if not pid or not params.get("assignmentId"):
            raise PlatformError("open this study from its MTurk HIT (workerId and assignmentId are missing)")
        sub = params.get("turkSubmitTo")
        if sub is not None and sub.rstrip("/") not in MTURK_HOSTS:
            raise PlatformError("turkSubmitTo is not an MTurk host")
    elif platform.name != "link" and not pid:
        raise PlatformError(f"open this study from {platform.name} (the URL parameter "
                            f"{ID_PARAM[platform.name]} is missing)")
    return Arrival(pid, params)


def _fill(url: str, participant: str | None) -> str:
    return url.replace("{participant}", quote(participant or "", safe=""))


def outcome_target(platform: StudyPlatform, status: str, platform_id: str | None,
                   params: Mapping[str, str]) -> dict:
    """Where a participant goes at the end. `status`: completed | screened_out.

    Returns {"redirect": URL | None, "code": str | None, "mturk": {"action", "assignmentId", "outcome"} | None}.
    """
    done = status == "completed"
    code = platform.completion_code if done else platform.screen_out_code
    if platform.name == "prolific":
        return {"redirect": PROLIFIC_COMPLETE + "?" + urlencode({"cc": code}) if code else None,
                "code": code, "mturk": None}
    if platform.name == "mturk":
        host = (params.get("turkSubmitTo") or MTURK_HOSTS[0]).rstrip("/")
        if host not in MTURK_HOSTS:
            host = MTURK_HOSTS[0]
        return {"redirect": None, "code": code,
                "mturk": {"action": host + "/mturk/externalSubmit", "assignmentId": params.get("assignmentId", ""),
                          "outcome": status}}
    url = platform.completion_url if done else platform.screen_out_url
    return {"redirect": _fill(url, platform_id) if url else None, "code": code, "mturk": None}


def frame_ancestors(platform: StudyPlatform) -> str:
    """CSP frame-ancestors: MTurk shows ExternalQuestion pages in a frame on its own hosts."""
    return " ".join(MTURK_HOSTS) if platform.name == "mturk" else "'none'"


def job_study_platforms(job_file: str | Path) -> dict[str, dict | None]:
    """Study id -> its validated `platform:` entry (model_dump) as written in the job file.

    Why read the file again: the planned study (jobfile.plan.PlannedStudy) does not carry the
    platform; the job file was already validated against the schema (jobfile.schema.Study.platform)
    when it was parsed, so this only picks the entries out. An unreadable file gives {}."""
    from flowcore.batch.jobfile.marks import load_yaml

    try:
        text = Path(job_file).read_text(encoding="utf-8")
    except OSError:
        return {}
    data, _ = load_yaml(text, job_file)
    if not isinstance(data, dict):
        return {}
    entries = ([data["study"]] if isinstance(data.get("study"), dict) else []) + [
        s for s in (data.get("studies") or []) if isinstance(s, dict)]
    out: dict[str, dict | None] = {}
    for s in entries:
        p = s.get("platform")
        out[str(s.get("id", "study"))] = None if p is None else StudyPlatform.model_validate(p).model_dump()
    return out
