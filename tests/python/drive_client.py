"""Drives a running bimloc with the client openapi-python-client generated from openapi.yaml.

Usage: python drive_client.py BASE_URL ADMIN_TOKEN CLIENT_TOKEN IFC_PATH ARCHIVE PHOTO PRIOR_JSON
(the generated package `bimloc_client` must be importable). Prints one line per check, which
tests/contract.rs asserts on; any exception fails the run.
"""

import json
import sys
import time

from bimloc_client import AuthenticatedClient, Client
from bimloc_client.api.bim import get_bim, put_bim
from bimloc_client.api.jobs import get_job
from bimloc_client.api.keyframes import import_keyframes, list_keyframes, list_spaces
from bimloc_client.api.localize import list_localizations, localize
from bimloc_client.api.projects import create_project, delete_project, get_project, list_projects
from bimloc_client.api.system import healthz
from bimloc_client.models import (
    Error,
    ImportKeyframesBody,
    ImportKeyframesBodyFeatures,
    LocalizeBody,
    Project,
    ProjectCreate,
    ProjectList,
    PutBimBody,
)
from bimloc_client.types import File

base, admin_token, client_token, ifc_path, archive_path, photo_path, prior_json = sys.argv[1:8]
admin = AuthenticatedClient(base_url=base, token=admin_token, raise_on_unexpected_status=True)
reader = AuthenticatedClient(base_url=base, token=client_token, raise_on_unexpected_status=True)
anonymous = Client(base_url=base, raise_on_unexpected_status=True)

print("health", healthz.sync(client=anonymous).status)

created = create_project.sync(client=admin, body=ProjectCreate(name="Client Made", description="from python"))
assert isinstance(created, Project), created
print("created", created.id, created.name, created.description, created.counts.keyframes, created.bim, created.model)

again = create_project.sync_detailed(client=admin, body=ProjectCreate(name="Client Made"))
assert isinstance(again.parsed, Error)
print("conflict", again.status_code.value, again.parsed.error.code)

listed = list_projects.sync(client=reader)
assert isinstance(listed, ProjectList)
print("listed", ",".join(p.id for p in listed.projects))

got = get_project.sync(project=created.id, client=reader)
assert isinstance(got, Project)
print("got", got.id, got.created_at.year >= 2024)

forbidden = delete_project.sync_detailed(project=created.id, client=reader)
print("forbidden", forbidden.status_code.value, forbidden.parsed.error.code)

with open(ifc_path, "rb") as f:
    ifc = f.read()
bim = put_bim.sync(
    project=created.id,
    client=admin,
    body=PutBimBody(ifc=File(payload=ifc, file_name="house.ifc", mime_type="application/x-step")),
)
print("bim", bim.schema, bim.size_bytes == len(ifc), bim.file_name)
download = get_bim.sync_detailed(project=created.id, client=reader)
print("download", download.status_code.value, download.content == ifc)

with open(archive_path, "rb") as f:
    job = import_keyframes.sync(
        project=created.id,
        client=admin,
        body=ImportKeyframesBody(
            archive=File(payload=f.read(), file_name="set.tar.gz"),
            features=ImportKeyframesBodyFeatures.SIFT,
        ),
    )
assert not isinstance(job, Error), job.error
for _ in range(600):
    job = get_job.sync(job=job.id, client=reader)
    if job.status.value in ("succeeded", "failed"):
        break
    time.sleep(0.1)
print("import", job.status.value, job.progress.done, job.progress.total, job.result["feature_kind"])
page = list_keyframes.sync(project=created.id, client=reader, limit=1000)
print("keyframes", len(page.keyframes), page.next_cursor, page.feature_kind)
print("spaces", ",".join(s.number for s in list_spaces.sync(project=created.id, client=reader).spaces))
with open(photo_path, "rb") as f:
    answer = localize.sync(
        project=created.id,
        client=reader,
        body=LocalizeBody(
            image=File(payload=f.read(), file_name="photo.png", mime_type="image/png"),
            prior=prior_json,
            options=json.dumps({"store": True}),
        ),
    )
print(
    "localize",
    answer.refined,
    answer.coarse_source.value,
    answer.frame.value,
    answer.space.number,
    answer.stored,
    answer.feature_kind,
)
history = list_localizations.sync(project=created.id, client=reader)
print("history", len(history.localizations), history.localizations[0].id == answer.id)

missing_job = get_job.sync_detailed(job="nope", client=reader)
print("job", missing_job.status_code.value, missing_job.parsed.error.code)

deleted = delete_project.sync_detailed(project=created.id, client=admin)
print("deleted", deleted.status_code.value)
missing = get_project.sync_detailed(project=created.id, client=reader)
print("missing", missing.status_code.value, missing.parsed.error.code)
