openapi: 3.1.0
info:
  title: bimloc
  version: 1.0.0
  summary: Visual localization of inspection photos in a building's BIM model.
  description: |
    An inspector's photo plus the building's BIM model (IFC) give the camera's 6-DoF pose in BIM
    coordinates, with its storey and room.

    **Conventions.** Everything under `/v1` speaks JSON unless an operation says otherwise.
    Poses are `world_from_camera`: the position is the camera centre in the IFC world (metres,
    Z up); the unit quaternion (`qw, qx, qy, qz`, Hamilton) rotates camera-frame vectors into the
    world; camera axes are OpenCV's (+x right, +y down, +z forward). Pixel coordinates use
    OpenCV's convention: the centre of the top-left pixel is (0, 0). Times are RFC 3339 UTC.

    **Errors.** Every error answers `{"error": {"code": "...", "message": "..."}}`. The `code` is
    stable snake_case; match on it, not on the message. Codes used everywhere:
    `unauthorized` (401), `forbidden` (403), `route_not_found` (404), `method_not_allowed` (405),
    `request_timeout` (408), `payload_too_large` (413), `unsupported_media_type` (415),
    `invalid_json`, `missing_field`, `invalid_body`, `invalid_query`, `invalid_path`,
    `invalid_multipart`, `invalid_field` (400; also a form field over its own limit), `conflict`
    (409: what the request writes under was deleted while it ran), `busy` (503, with
    `Retry-After`), `database_busy` (503, with `Retry-After`: another writer held the database's
    lock past the busy timeout), `internal` (500).

    **Auth.** Bearer tokens (`Authorization: Bearer TOKEN`). When any token is configured:
    every `GET` under `/v1` needs a client or an admin token, `localize` needs a client or an
    admin token, and every other write needs an admin token; `/healthz`, `/readyz`, `/metrics`,
    `/openapi.yaml`, `/docs` and the viewer's page `/viewer` are public (the viewer asks for a
    token and sends it with its API calls). With no token configured the service is open (and
    serves on loopback only, unless started with `--insecure-open`).

    **Limits.** JSON bodies: `--max-json-bytes` (1 MiB). Uploads (keyframe archive, IFC, ONNX):
    `--max-upload-bytes` (2 GiB; IFC and ONNX files are further bounded by SQLite's 1 GB BLOB).
    Photos: `--max-image-bytes` (32 MiB). CPU-heavy requests (import, localize) run at most
    `--cpu-workers` at a time; beyond that they answer 503 `busy` with `Retry-After` (a keyframe
    import holds one worker while it runs). Connections: at most `--max-connections` (1024) are
    open; one more closes the oldest idle one. A new connection's first request header must be
    complete within `--header-timeout-secs` (10 s), and an idle kept-alive connection is closed
    `--keep-alive-secs` (30 s) after its last response.
  license:
    name: Apache-2.0
    identifier: Apache-2.0
servers:
  - url: /
tags:
  - name: projects
    description: Buildings that photos are localized in.
  - name: bim
    description: The project's BIM model (IFC).
  - name: keyframes
    description: The keyframe database photos are matched against (rendered views with known poses).
  - name: model
    description: The project's PoseNet model (ONNX, contract posenet-v1).
  - name: localize
    description: Localizing photos, and their history.
  - name: jobs
    description: Background work such as keyframe imports.
  - name: system
    description: Health, readiness, metrics and this contract.

paths:
  /healthz:
    get:
      tags: [system]
      operationId: healthz
      summary: The process is alive.
      security: []
      responses:
        '200':
          description: Alive.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Health'}
  /readyz:
    get:
      tags: [system]
      operationId: readyz
      summary: The database is reachable.
      security: []
      responses:
        '200':
          description: Ready.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Ready'}
        '503': {$ref: '#/components/responses/NotReady'}
  /metrics:
    get:
      tags: [system]
      operationId: metrics
      summary: Prometheus metrics.
      description: |
        Text exposition format 0.0.4: `bimloc_http_requests_total` and the histogram
        `bimloc_http_request_duration_seconds`, both labelled by `method`, `route` (the matched
        path template, or `unmatched`) and `status`; gauges `bimloc_cpu_workers` and
        `bimloc_cpu_workers_busy`; gauges `bimloc_index_cache_projects` and
        `bimloc_index_cache_bytes` (the keyframe indexes held in memory, at most
        `--index-cache-bytes`); gauge `bimloc_model_cache_models` (PoseNet sessions held in
        memory: at most 4, and none of a model that no project uses any more).
      security: []
      responses:
        '200':
          description: The metrics.
          content:
            text/plain:
              schema: {type: string}
  /openapi.yaml:
    get:
      tags: [system]
      operationId: openapi
      summary: This contract.
      security: []
      responses:
        '200':
          description: The OpenAPI document. A Swagger UI for it is at `/docs`.
          content:
            application/yaml:
              schema: {type: string}

  /v1/projects:
    post:
      tags: [projects]
      operationId: create_project
      summary: Create a project.
      security: [{bearerAuth: []}]
      requestBody:
        required: true
        content:
          application/json:
            schema: {$ref: '#/components/schemas/ProjectCreate'}
      responses:
        '201':
          description: Created.
          headers:
            Location:
              description: The project's URL.
              schema: {type: string}
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Project'}
        '400': {$ref: '#/components/responses/BadRequest'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '403': {$ref: '#/components/responses/Forbidden'}
        '409':
          description: '`project_exists`: the id is taken.'
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Error'}
        '413': {$ref: '#/components/responses/PayloadTooLarge'}
        '415': {$ref: '#/components/responses/UnsupportedMediaType'}
    get:
      tags: [projects]
      operationId: list_projects
      summary: List the projects, oldest first.
      security: [{bearerAuth: []}]
      responses:
        '200':
          description: The projects.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/ProjectList'}
        '401': {$ref: '#/components/responses/Unauthorized'}
  /v1/projects/{project}:
    parameters:
      - $ref: '#/components/parameters/project'
    get:
      tags: [projects]
      operationId: get_project
      summary: One project.
      security: [{bearerAuth: []}]
      responses:
        '200':
          description: The project.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Project'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '404': {$ref: '#/components/responses/ProjectNotFound'}
    delete:
      tags: [projects]
      operationId: delete_project
      summary: Delete a project and everything it owns.
      description: |
        Removes the project with its BIM model, keyframe sets, keyframes and features, spaces,
        PoseNet model, localizations and jobs, in one transaction.
      security: [{bearerAuth: []}]
      responses:
        '204':
          description: Deleted.
        '401': {$ref: '#/components/responses/Unauthorized'}
        '403': {$ref: '#/components/responses/Forbidden'}
        '404': {$ref: '#/components/responses/ProjectNotFound'}

  /v1/projects/{project}/bim:
    parameters:
      - $ref: '#/components/parameters/project'
    put:
      tags: [bim]
      operationId: put_bim
      summary: Upload (or replace) the project's IFC file.
      description: |
        The file is stored with its SHA-256 and size, and with the schema (`FILE_SCHEMA`) and the
        originating application (`FILE_NAME`'s originating_system) read from its STEP header.
        A file that is not IFC in STEP form (ISO 10303-21) is refused with 415 `not_ifc`.
      security: [{bearerAuth: []}]
      requestBody:
        required: true
        content:
          multipart/form-data:
            schema:
              type: object
              required: [ifc]
              properties:
                ifc:
                  type: string
                  format: binary
                  description: The IFC file (STEP physical file, e.g. `.ifc`).
            encoding:
              ifc:
                contentType: application/x-step, application/octet-stream
      responses:
        '200':
          description: Stored.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/BimSummary'}
        '400': {$ref: '#/components/responses/BadRequest'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '403': {$ref: '#/components/responses/Forbidden'}
        '404': {$ref: '#/components/responses/ProjectNotFound'}
        '413': {$ref: '#/components/responses/PayloadTooLarge'}
        '415':
          description: '`not_ifc`: the file is not IFC; `unsupported_media_type`: the body is not multipart.'
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Error'}
    get:
      tags: [bim]
      operationId: get_bim
      summary: Download the project's IFC file.
      security: [{bearerAuth: []}]
      responses:
        '200':
          description: The IFC file as uploaded (with `Content-Disposition` naming it).
          headers:
            Content-Disposition:
              schema: {type: string}
            ETag:
              description: The quoted SHA-256 of the file.
              schema: {type: string}
          content:
            application/x-step:
              schema: {type: string, format: binary}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '404':
          description: '`project_not_found`, or `bim_not_found` when the project has no IFC file.'
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Error'}

  /v1/projects/{project}/keyframes:
    parameters:
      - $ref: '#/components/parameters/project'
    post:
      tags: [keyframes]
      operationId: import_keyframes
      summary: Import a keyframe dataset (replaces the active keyframe set when it succeeds, or adds to it with `mode` `append`).
      description: |
        The dataset (format v1, `docs/dataset-format.md`, or Isaac Sim Replicator BasicWriter
        output) as a `.zip`, `.tar` or `.tar.gz` archive. The import runs in the background:
        the answer is the job; follow it at `/v1/jobs/{job}`. All or nothing: a failed or
        interrupted import leaves the previous keyframe set intact. When the project has a BIM
        model and the manifest's `source.bim_sha256` names another file, the import fails with
        `bim_mismatch` (409) unless `force` is true. `features` chooses the feature kind of the
        new set (`orb` or `sift`, RootSIFT; default: the service's `--features`, `sift` unless
        configured otherwise): photos localized against the set are described with the same
        kind and settings. `mode` `append` adds the dataset's frames to the active set instead
        (a capture of the real building beside the BIM's renders, `docs/dataset-format.md`):
        they are described with the set's own feature kind and settings, the set's spaces and
        mesh stay (the dataset's are not read), and the set's `revision` goes up; all or nothing
        as a replacing import. It answers 409 `no_keyframe_set` without an active set,
        `keyframe_name_taken` when a frame's name is one of the set's, `feature_kind_mismatch`
        when `features` names another kind than the set's, `keyframe_set_unreadable` when the
        set's stored feature config does not parse, and the job fails `set_replaced` when the
        set was replaced while the frames were described. Sensor depth (a phone's, a scanner's)
        may be smaller than the image with its aspect ratio, and declares its noise as the
        manifest's `depth.sigma_m`. Posed photos without depth (a manifest with no `depth`
        section: a capture without a depth sensor) are taken only with `mode` `append` into a
        set that has a mesh: each frame's depth is ray-cast from the mesh at its pose, and the
        job's result counts them as `depth_from_mesh`; otherwise 422 `depth_missing`, or 409
        `no_mesh` when the set has no mesh. The archive is unpacked and validated
        before the job starts, so bad input answers at once: 415 `archive_format_unknown`; 422
        `archive_unsafe_path` (zip-slip, links), `archive_path_conflict` (a file and a directory
        of the same name), `archive_name_too_long` (a name over 255 bytes, a path over 1024),
        `archive_too_large` (expands past
        `--max-archive-expanded-bytes`), `manifest_missing`, `manifest_invalid`,
        `unsupported_version`, `poses_missing`, `csv_invalid`, `pose_invalid` (NaN, non-unit
        quaternion), `duplicate_name`, `file_missing`, `image_size_mismatch`,
        `depth_encoding_mismatch`, `intrinsics_invalid`, `spaces_invalid`, `wrong_role`,
        `depth_missing` (keyframes without depth, not appended),
        `mesh_invalid` (an optional `mesh.ply` that is not a binary little-endian PLY of
        triangles, or whose SHA-256 is not the manifest's), `mesh_mismatch` (under 80 % of the
        keyframe depth pixels sampled agree with the mesh's depth within 2 cm or 1 %: another
        frame or unit); the message names the file and, for poses.csv, the line. The mesh,
        when given, is stored with the set (the job's `result.mesh` gives its triangles and
        depth agreement): photos localized with `options.keep` get their depth from it. Failures while features are
        extracted (e.g. `image_invalid`, also for a truncated or corrupt JPEG; `depth_invalid`)
        fail the job with that code. The archive is stored with the job in the database before the
        answer, so any replica may run it: the job waits, `queued`, for an import worker of any
        replica (`--import-workers`) and a CPU worker there. When the replica running it stops, the
        job goes back to the queue and runs again from the stored archive (`attempts`, at most 3
        runs; then it fails as `interrupted`).
      security: [{bearerAuth: []}]
      requestBody:
        required: true
        content:
          multipart/form-data:
            schema:
              type: object
              required: [archive]
              properties:
                archive:
                  type: string
                  format: binary
                  description: The dataset archive (`.zip`, `.tar`, `.tar.gz`).
                force:
                  type: boolean
                  default: false
                  description: Import even when the manifest's `source.bim_sha256` names another BIM file.
                features:
                  type: string
                  enum: [orb, sift]
                  description: 'The feature kind to extract: `orb` (256-bit ORB, Hamming matching) or `sift` (RootSIFT, 128 dimensions, Euclidean matching). Default: the service''s `--features` (`BIMLOC_FEATURES`). Anything else answers 400 `invalid_field`.'
                mode:
                  type: string
                  enum: [replace, append]
                  default: replace
                  description: '`replace`: the dataset becomes the project''s keyframe set. `append`: its frames are added to the active set, described with the set''s feature kind and settings. Anything else answers 400 `invalid_field`.'
      responses:
        '202':
          description: Accepted; the import job.
          headers:
            Location:
              description: The job's URL.
              schema: {type: string}
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Job'}
        '400': {$ref: '#/components/responses/BadRequest'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '403': {$ref: '#/components/responses/Forbidden'}
        '404': {$ref: '#/components/responses/ProjectNotFound'}
        '409':
          description: '`bim_mismatch`: the dataset was rendered from another BIM file than the project''s (see `force`). With `mode` `append`: `no_keyframe_set`, `keyframe_name_taken`, `feature_kind_mismatch`, `keyframe_set_unreadable`, `no_mesh` (frames without depth, a set without a mesh). Imports queue one after the other; a second one waits as a `queued` job.'
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Error'}
        '413': {$ref: '#/components/responses/PayloadTooLarge'}
        '415': {$ref: '#/components/responses/UnsupportedMediaType'}
        '422': {$ref: '#/components/responses/Unprocessable'}
        '503': {$ref: '#/components/responses/Busy'}
    get:
      tags: [keyframes]
      operationId: list_keyframes
      summary: Page through the active keyframe set.
      security: [{bearerAuth: []}]
      parameters:
        - $ref: '#/components/parameters/limit'
        - $ref: '#/components/parameters/cursor'
      responses:
        '200':
          description: One page of keyframes, in id order.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/KeyframePage'}
        '400': {$ref: '#/components/responses/BadRequest'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '404': {$ref: '#/components/responses/ProjectNotFound'}
  /v1/projects/{project}/keyframes/{keyframe}:
    parameters:
      - $ref: '#/components/parameters/project'
      - $ref: '#/components/parameters/keyframe'
    get:
      tags: [keyframes]
      operationId: get_keyframe
      summary: One keyframe of the active set.
      security: [{bearerAuth: []}]
      responses:
        '200':
          description: The keyframe.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Keyframe'}
        '400': {$ref: '#/components/responses/BadRequest'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '404': {$ref: '#/components/responses/KeyframeNotFound'}
    delete:
      tags: [keyframes]
      operationId: delete_keyframe
      summary: Remove a keyframe kept from a photo.
      description: |
        Removes a keyframe whose `origin` is `photo` (kept by a localize request with
        `options.keep`) from the active set; later localizations no longer match it. Keyframes
        imported with the set (`origin` `render`) are not removed one by one: 409
        `keyframe_not_photo` (import the set again to change them).
      security: [{bearerAuth: []}]
      responses:
        '204':
          description: Removed.
        '401': {$ref: '#/components/responses/Unauthorized'}
        '403': {$ref: '#/components/responses/Forbidden'}
        '404': {$ref: '#/components/responses/KeyframeNotFound'}
        '409':
          description: '`keyframe_not_photo`: the keyframe came with the set''s import.'
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Error'}
  /v1/projects/{project}/keyframes/{keyframe}/image:
    parameters:
      - $ref: '#/components/parameters/project'
      - $ref: '#/components/parameters/keyframe'
    get:
      tags: [keyframes]
      operationId: get_keyframe_image
      summary: The keyframe's RGB image, as imported.
      security: [{bearerAuth: []}]
      responses:
        '200':
          description: The image.
          content:
            image/png:
              schema: {type: string, format: binary}
            image/jpeg:
              schema: {type: string, format: binary}
        '400': {$ref: '#/components/responses/BadRequest'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '404': {$ref: '#/components/responses/KeyframeNotFound'}
  /v1/projects/{project}/spaces:
    parameters:
      - $ref: '#/components/parameters/project'
    get:
      tags: [keyframes]
      operationId: list_spaces
      summary: The project's rooms (IfcSpace), as the last keyframe import's spaces.json gave them.
      security: [{bearerAuth: []}]
      responses:
        '200':
          description: The rooms, by storey elevation and number.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/SpaceList'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '404': {$ref: '#/components/responses/ProjectNotFound'}

  /v1/projects/{project}/model:
    parameters:
      - $ref: '#/components/parameters/project'
    put:
      tags: [model]
      operationId: put_model
      summary: Upload (or replace) the project's PoseNet model.
      description: |
        An ONNX file that keeps contract `posenet-v1` (`docs/model-contract.md`): input `image`
        float32 `[N,3,H,W]`; outputs `position` `[N,3]` and `orientation` `[N,4]`
        (`qw,qx,qy,qz`); input size, mean and std from its metadata properties (`bimloc.*`). A
        file that is not ONNX is refused with 415 `not_onnx`; an ONNX model that breaks the
        contract (names, element types, shapes, metadata) or that ONNX Runtime cannot load with
        422 `model_contract_violation`. The message says what is wrong; nothing is stored then.
        The model is loaded (and kept warm for localize) before it is stored, so this takes a
        CPU worker.
      security: [{bearerAuth: []}]
      requestBody:
        required: true
        content:
          multipart/form-data:
            schema:
              type: object
              required: [model]
              properties:
                model:
                  type: string
                  format: binary
                  description: The ONNX file.
      responses:
        '200':
          description: Stored.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Model'}
        '400': {$ref: '#/components/responses/BadRequest'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '403': {$ref: '#/components/responses/Forbidden'}
        '404': {$ref: '#/components/responses/ProjectNotFound'}
        '413': {$ref: '#/components/responses/PayloadTooLarge'}
        '415':
          description: '`not_onnx`: the file is not an ONNX model; `unsupported_media_type`: the body is not multipart.'
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Error'}
        '422':
          description: '`model_contract_violation`: an ONNX model that breaks contract posenet-v1; the message says what is wrong.'
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Error'}
        '503': {$ref: '#/components/responses/Busy'}
    get:
      tags: [model]
      operationId: get_model
      summary: Describe the project's PoseNet model.
      security: [{bearerAuth: []}]
      responses:
        '200':
          description: The model.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Model'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '404':
          description: '`project_not_found`, or `model_not_found` when the project has no model.'
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Error'}

  /v1/projects/{project}/localize:
    parameters:
      - $ref: '#/components/parameters/project'
    post:
      tags: [localize]
      operationId: localize
      summary: Localize a photo.
      description: |
        With a `prior` (an app's last fix, a point picked on the plan): feature matching (the
        keyframe set's kind: ORB or RootSIFT) against the keyframes nearest it, PnP-RANSAC, and
        guided re-matching with the first pose until the inlier set settles. Without one: place
        recognition over every keyframe of the set (a visual vocabulary trained on the set's
        own descriptors, TF-IDF scores, the 100 best re-ranked by their matches with the photo's strongest features and grouped into places by the 3D
        points they share; the keyframes around the PoseNet model's coarse pose, when the
        project has a model, are one more place scored the same way), then each place matched
        and solved alone, best first (3 at most; `retrieval` in the answer says which). A photo
        that cannot be refined still gets the coarse pose (the prior, PoseNet's, or the first
        ranked keyframe's) with `refined: false` and a `reason`. 409 `keyframe_set_unreadable`
        when the active keyframe set's stored feature config cannot be read (import the
        keyframes again). Without a prior: 422 `no_coarse_pose` when the project has neither a
        model nor keyframes (or `refine` is false and there is no model), 422
        `place_not_found` when no keyframe shares a visual word with the photo. Images: 400 `empty_image`, 415 `unsupported_image_format` (not
        JPEG or PNG), 422 `image_invalid` (corrupt or truncated, JPEGs included), 422
        `image_too_large` (more than `--max-photo-pixels`, 24 megapixels by default, refused
        from the header before decoding), 413 `payload_too_large` (over
        `--max-image-bytes`); 400 `invalid_field` for malformed `intrinsics`, `prior` or
        `options` JSON (or one over 4096 bytes), 422 `intrinsics_invalid` for unusable
        intrinsics. 404 `project_not_found` also when the project is deleted while its photo
        is localized.
        With `options.store` the answer is kept in the project's history.
      security: [{bearerAuth: []}]
      requestBody:
        required: true
        content:
          multipart/form-data:
            schema:
              type: object
              required: [image]
              properties:
                image:
                  type: string
                  format: binary
                  description: The photo, JPEG or PNG (EXIF orientation is honoured).
                intrinsics:
                  type: string
                  description: 'JSON text, a `LocalizeIntrinsics`: `{"fx": .., "fy": .., "cx": .., "cy": ..}` for the uploaded pixel grid. Default: from EXIF (35 mm equivalent), else fx = fy = 1.2 x the longer side at the image centre.'
                prior:
                  type: string
                  description: 'JSON text, a `Pose`: used instead of the PoseNet model (e.g. an app''s last fix).'
                options:
                  type: string
                  description: 'JSON text, a `LocalizeOptions`.'
            encoding:
              image:
                contentType: image/jpeg, image/png
      responses:
        '200':
          description: The pose.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Localization'}
        '400': {$ref: '#/components/responses/BadRequest'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '403': {$ref: '#/components/responses/Forbidden'}
        '404': {$ref: '#/components/responses/ProjectNotFound'}
        '409':
          description: '`keyframe_set_unreadable`: the active keyframe set''s stored feature config cannot be read; import the keyframes again.'
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Error'}
        '413': {$ref: '#/components/responses/PayloadTooLarge'}
        '415': {$ref: '#/components/responses/UnsupportedMediaType'}
        '422': {$ref: '#/components/responses/Unprocessable'}
        '503': {$ref: '#/components/responses/Busy'}
  /v1/projects/{project}/localizations:
    parameters:
      - $ref: '#/components/parameters/project'
    get:
      tags: [localize]
      operationId: list_localizations
      summary: The project's stored localizations, newest first.
      security: [{bearerAuth: []}]
      parameters:
        - $ref: '#/components/parameters/limit'
        - $ref: '#/components/parameters/cursor'
      responses:
        '200':
          description: One page of localizations.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/LocalizationPage'}
        '400': {$ref: '#/components/responses/BadRequest'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '404': {$ref: '#/components/responses/ProjectNotFound'}
  /v1/projects/{project}/localizations/{localization}:
    parameters:
      - $ref: '#/components/parameters/project'
      - $ref: '#/components/parameters/localization'
    get:
      tags: [localize]
      operationId: get_localization
      summary: One stored localization, with its inlier matches (for the viewer).
      security: [{bearerAuth: []}]
      responses:
        '200':
          description: The localization.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/LocalizationDetail'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '404': {$ref: '#/components/responses/LocalizationNotFound'}
  /v1/projects/{project}/localizations/{localization}/thumbnail:
    parameters:
      - $ref: '#/components/parameters/project'
      - $ref: '#/components/parameters/localization'
    get:
      tags: [localize]
      operationId: get_localization_thumbnail
      summary: The stored photo, as a JPEG whose longest side is at most 640 px.
      description: Inlier pixel coordinates in `LocalizationDetail` are in the uploaded photo's pixel grid; scale them by `thumbnail_scale` to draw them on this image.
      security: [{bearerAuth: []}]
      responses:
        '200':
          description: The thumbnail.
          content:
            image/jpeg:
              schema: {type: string, format: binary}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '404': {$ref: '#/components/responses/LocalizationNotFound'}

  /v1/jobs/{job}:
    parameters:
      - name: job
        in: path
        required: true
        description: The job's id (a UUID).
        schema: {type: string}
    get:
      tags: [jobs]
      operationId: get_job
      summary: A job's status, progress and error.
      security: [{bearerAuth: []}]
      responses:
        '200':
          description: The job.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Job'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '404':
          description: '`job_not_found`.'
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Error'}

components:
  securitySchemes:
    bearerAuth:
      type: http
      scheme: bearer
      description: An admin token (everything) or a client token (reads and localize).

  parameters:
    project:
      name: project
      in: path
      required: true
      description: The project's id, a slug `[a-z0-9][a-z0-9_-]{0,62}`.
      schema: {type: string}
    keyframe:
      name: keyframe
      in: path
      required: true
      description: The keyframe's id (an integer).
      schema: {type: integer, format: int64}
    localization:
      name: localization
      in: path
      required: true
      description: The localization's id (a UUID).
      schema: {type: string}
    limit:
      name: limit
      in: query
      required: false
      description: Items per page (1 to 1000).
      schema: {type: integer, minimum: 1, maximum: 1000, default: 100}
    cursor:
      name: cursor
      in: query
      required: false
      description: '`next_cursor` of the previous page; omit for the first page.'
      schema: {type: string}

  responses:
    BadRequest:
      description: 'Malformed request: `invalid_json`, `missing_field`, `invalid_body`, `invalid_query`, `invalid_path`, `invalid_multipart`, `invalid_project_id`, `invalid_name`, ... (see the message).'
      content:
        application/json:
          schema: {$ref: '#/components/schemas/Error'}
    Unauthorized:
      description: '`unauthorized`: no token, or an unknown one.'
      headers:
        WWW-Authenticate:
          schema: {type: string}
      content:
        application/json:
          schema: {$ref: '#/components/schemas/Error'}
    Forbidden:
      description: '`forbidden`: this needs an admin token.'
      content:
        application/json:
          schema: {$ref: '#/components/schemas/Error'}
    ProjectNotFound:
      description: '`project_not_found`.'
      content:
        application/json:
          schema: {$ref: '#/components/schemas/Error'}
    KeyframeNotFound:
      description: '`project_not_found` or `keyframe_not_found`.'
      content:
        application/json:
          schema: {$ref: '#/components/schemas/Error'}
    LocalizationNotFound:
      description: '`project_not_found` or `localization_not_found`.'
      content:
        application/json:
          schema: {$ref: '#/components/schemas/Error'}
    PayloadTooLarge:
      description: "`payload_too_large`: the body is over the route's limit."
      content:
        application/json:
          schema: {$ref: '#/components/schemas/Error'}
    UnsupportedMediaType:
      description: '`unsupported_media_type`: the body is not of the type the route takes.'
      content:
        application/json:
          schema: {$ref: '#/components/schemas/Error'}
    Unprocessable:
      description: 'Well-formed but unusable content: `model_contract_violation`, `no_model`, ... (see the message).'
      content:
        application/json:
          schema: {$ref: '#/components/schemas/Error'}
    Busy:
      description: '`busy`: every CPU worker is taken, or `database_busy`: the database was locked; retry after `Retry-After` seconds.'
      headers:
        Retry-After:
          schema: {type: integer}
      content:
        application/json:
          schema: {$ref: '#/components/schemas/Error'}
    NotReady:
      description: '`not_ready`: the database cannot be reached.'
      content:
        application/json:
          schema: {$ref: '#/components/schemas/Error'}

  schemas:
    Error:
      type: object
      required: [error]
      properties:
        error:
          $ref: '#/components/schemas/ErrorDetail'
    ErrorDetail:
      type: object
      required: [code, message]
      properties:
        code:
          type: string
          description: Stable snake_case code, e.g. `project_not_found`.
        message:
          type: string
          description: Human-readable explanation.
    Health:
      type: object
      required: [status, version]
      properties:
        status: {type: string, enum: [ok]}
        version: {type: string}
    Ready:
      type: object
      required: [status]
      properties:
        status: {type: string, enum: [ready]}

    ProjectCreate:
      type: object
      additionalProperties: false
      required: [name]
      properties:
        name:
          type: string
          minLength: 1
          maxLength: 200
          description: Human name.
        description:
          type: string
          maxLength: 10000
          description: Free text (default empty).
        id:
          type: string
          pattern: '^[a-z0-9][a-z0-9_-]{0,62}$'
          description: The id to use in paths; default a slug of the name (`FZK Haus` -> `fzk-haus`).
    Project:
      type: object
      required: [id, name, description, created_at, updated_at, counts, feature_kind, bim, model]
      properties:
        id: {type: string, description: 'What `{project}` takes in every path.'}
        name: {type: string}
        description: {type: string}
        created_at: {type: string, format: date-time}
        updated_at: {type: string, format: date-time, description: Last change to the project or anything it owns.}
        counts: {$ref: '#/components/schemas/ProjectCounts'}
        feature_kind:
          type: [string, 'null']
          enum: [orb, sift, null]
          description: The feature kind of the active keyframe set; null without one.
        bim:
          oneOf:
            - $ref: '#/components/schemas/BimSummary'
            - type: 'null'
          description: The IFC file, or null.
        model:
          oneOf:
            - $ref: '#/components/schemas/ModelSummary'
            - type: 'null'
          description: The PoseNet model, or null.
    ProjectCounts:
      type: object
      required: [keyframes, spaces, localizations]
      properties:
        keyframes: {type: integer, minimum: 0, description: Keyframes in the active set.}
        spaces: {type: integer, minimum: 0}
        localizations: {type: integer, minimum: 0, description: Stored localizations.}
    ProjectList:
      type: object
      required: [projects]
      properties:
        projects:
          type: array
          items: {$ref: '#/components/schemas/Project'}
    BimSummary:
      type: object
      required: [file_name, sha256, size_bytes, schema, originating_system, uploaded_at]
      properties:
        file_name: {type: string}
        sha256: {type: string, description: Lower-case hex SHA-256 of the file.}
        size_bytes: {type: integer, minimum: 0}
        schema: {type: string, description: 'FILE_SCHEMA of the STEP header, e.g. `IFC4`, `IFC2X3`.'}
        originating_system:
          type: [string, 'null']
          description: The application that wrote the file (FILE_NAME's originating_system).
        uploaded_at: {type: string, format: date-time}
    ModelSummary:
      type: object
      required: [sha256, size_bytes, contract, input_width, input_height, uploaded_at]
      properties:
        sha256: {type: string}
        size_bytes: {type: integer, minimum: 0}
        contract: {type: string, description: 'e.g. `posenet-v1`.'}
        input_width: {type: integer, minimum: 1}
        input_height: {type: integer, minimum: 1}
        uploaded_at: {type: string, format: date-time}
    Model:
      type: object
      required: [file_name, sha256, size_bytes, contract, input_width, input_height, mean, std, metadata, uploaded_at]
      properties:
        file_name: {type: string, description: The uploaded file name, as given.}
        sha256: {type: string, description: Lower-case hex SHA-256 of the ONNX file.}
        size_bytes: {type: integer, minimum: 0}
        contract: {type: string, description: '`posenet-v1`.'}
        input_width: {type: integer, minimum: 1, description: Network input width, pixels.}
        input_height: {type: integer, minimum: 1, description: Network input height, pixels.}
        mean:
          type: array
          items: {type: number}
          minItems: 3
          maxItems: 3
          description: 'Per-channel RGB mean (0..1 scale) the input is normalised with: `(rgb / 255 - mean) / std`.'
        std:
          type: array
          items: {type: number}
          minItems: 3
          maxItems: 3
          description: Per-channel RGB standard deviation (0..1 scale).
        metadata:
          type: object
          additionalProperties: {type: string}
          description: 'Every metadata property of the ONNX model (`bimloc.contract`, `bimloc.input_size`, `bimloc.mean`, `bimloc.std`, `bimloc.preset`, `bimloc.dataset_sha256`, and any other), as strings.'
        uploaded_at: {type: string, format: date-time}

    Position:
      type: object
      required: [x, y, z]
      description: A point in the IFC world, metres, Z up.
      properties:
        x: {type: number}
        y: {type: number}
        z: {type: number}
    Orientation:
      type: object
      required: [qw, qx, qy, qz]
      description: Unit quaternion (Hamilton) rotating camera-frame vectors into the world.
      properties:
        qw: {type: number}
        qx: {type: number}
        qy: {type: number}
        qz: {type: number}
    Pose:
      type: object
      required: [position, orientation]
      description: '`world_from_camera`: camera centre and orientation in the IFC world; OpenCV camera axes.'
      properties:
        position: {$ref: '#/components/schemas/Position'}
        orientation: {$ref: '#/components/schemas/Orientation'}
    Intrinsics:
      type: object
      required: [fx, fy, cx, cy]
      description: Pinhole intrinsics in pixels, OpenCV convention (centre of the top-left pixel is (0, 0)).
      properties:
        fx: {type: number, exclusiveMinimum: 0}
        fy: {type: number, exclusiveMinimum: 0}
        cx: {type: number}
        cy: {type: number}

    Keyframe:
      type: object
      required: [id, name, pose, width, height, intrinsics, space, storey, path, path_index, feature_count, origin, localization_id, kept_at]
      properties:
        id: {type: integer, format: int64}
        name: {type: string, description: The dataset frame name.}
        pose: {$ref: '#/components/schemas/Pose'}
        width: {type: integer}
        height: {type: integer}
        intrinsics: {$ref: '#/components/schemas/Intrinsics'}
        space: {type: [string, 'null'], description: Room number from poses.csv.}
        storey: {type: [string, 'null']}
        path: {type: [string, 'null'], description: Inspection path id.}
        path_index: {type: [integer, 'null']}
        feature_count: {type: integer, minimum: 0, description: Features (of the set's kind) lifted to 3D.}
        origin:
          type: string
          enum: [render, photo]
          description: '`render`: imported with the set; `photo`: a localized photo kept as a keyframe (`options.keep`), its depth ray-cast from the set''s mesh at the refined pose.'
        localization_id: {type: [string, 'null'], description: 'Photo keyframes: the stored localization it was kept from (null when the answer was not stored).'}
        kept_at: {type: [string, 'null'], format: date-time, description: 'Photo keyframes: when it was kept.'}
    KeyframePage:
      type: object
      required: [feature_kind, keyframes, next_cursor]
      properties:
        feature_kind:
          type: [string, 'null']
          enum: [orb, sift, null]
          description: The feature kind of the active keyframe set; null without one.
        keyframes:
          type: array
          items: {$ref: '#/components/schemas/Keyframe'}
        next_cursor:
          type: [string, 'null']
          description: Pass as `cursor` for the next page; null on the last page.
    Space:
      type: object
      required: [id, number, name, storey, elevation, z_min, z_max, footprint]
      properties:
        id: {type: integer, format: int64}
        number: {type: string, description: Room number (IfcSpace Name).}
        name: {type: string, description: Room name (IfcSpace LongName).}
        storey: {type: string}
        elevation: {type: number, description: Storey elevation, metres.}
        z_min: {type: number}
        z_max: {type: number}
        footprint:
          type: array
          description: Outline on the plan, `[x, y]` world metres.
          items:
            type: array
            items: {type: number}
            minItems: 2
            maxItems: 2
    SpaceList:
      type: object
      required: [spaces]
      properties:
        spaces:
          type: array
          items: {$ref: '#/components/schemas/Space'}

    Job:
      type: object
      required: [id, kind, project, status, progress, error, result, created_at, started_at, finished_at, attempts]
      properties:
        id: {type: string}
        kind: {type: string, description: 'e.g. `keyframe_import`.'}
        project: {type: [string, 'null']}
        status:
          type: string
          enum: [queued, running, succeeded, failed]
        progress: {$ref: '#/components/schemas/JobProgress'}
        error:
          oneOf:
            - $ref: '#/components/schemas/ErrorDetail'
            - type: 'null'
          description: 'Why it failed (e.g. `interrupted` when the service, or the replica running it, stopped meanwhile and the job could not run again: no complete stored upload, or 3 runs).'
        result:
          oneOf:
            - type: object
              additionalProperties: true
            - type: 'null'
          description: Kind-specific summary when it succeeded.
        created_at: {type: string, format: date-time}
        started_at: {type: [string, 'null'], format: date-time}
        finished_at: {type: [string, 'null'], format: date-time}
        attempts:
          type: integer
          minimum: 0
          description: >-
            How many times a replica started running the job: 0 while it waits in the queue, 2 or 3
            when the replica running it stopped and another (or the restarted service) ran it again
            from the archive stored with it. `started_at` is the first start.
    JobProgress:
      type: object
      required: [phase, done, total]
      properties:
        phase: {type: [string, 'null'], description: 'What it does now, e.g. `extracting_features`.'}
        done: {type: integer, minimum: 0}
        total: {type: integer, minimum: 0, description: 0 while not known.}

    LocalizeIntrinsics:
      type: object
      required: [fx, fy, cx, cy]
      description: The `intrinsics` form field of localize.
      properties:
        fx: {type: number, exclusiveMinimum: 0}
        fy: {type: number, exclusiveMinimum: 0}
        cx: {type: number}
        cy: {type: number}
    LocalizeOptions:
      type: object
      description: The `options` form field of localize.
      properties:
        refine: {type: boolean, default: true, description: Refine the coarse pose with feature matching + PnP.}
        top_k: {type: integer, minimum: 1, description: Keyframes shortlisted around the coarse pose.}
        retrieval_k: {type: integer, minimum: 0, description: "Without a prior: the keyframes place recognition ranks and groups into places (default 100); 0 turns place recognition off (only the keyframes around PoseNet's coarse pose). With a prior: further keyframes matched against, those with the most votes when the photo's features are matched against every keyframe feature of the project at once (hashed); default 0 (the client's pose is trusted)."}
        max_features: {type: integer, minimum: 100, description: Features (of the keyframe set's kind) extracted from the photo.}
        store: {type: boolean, default: false, description: Keep the answer (and a thumbnail) in the project's history.}
        keep:
          type: boolean
          default: false
          description: 'Keep the photo as a keyframe of the project''s set when its pose is confident, so that later photos of the place match its real appearance (the map learns). Needs an admin token when the service has tokens (403 otherwise), and a set imported with a mesh. Qualifies: a refined pose with at least 40 inliers, a camera-centre standard deviation of at most 5 cm, inliers reprojecting within 2 px (median, rechecked at the pose), and at least 90 % of the inliers'' 3D points the first surface the mesh shows from the camera centre. The answer''s `kept` says what happened.'
    KeptReport:
      type: object
      required: [keyframe_id, reason, visible_share, features]
      properties:
        keyframe_id: {type: [integer, 'null'], format: int64, description: 'The new keyframe (null: not kept).'}
        reason:
          type: [string, 'null']
          description: 'Why not: `not_refined`, `no_keyframes`, `no_mesh` (the set was imported without `mesh.ply`), `few_inliers`, `uncertain`, `inconsistent` (the inliers do not reproject at the pose), `mesh_disagrees` (the mesh shows other surfaces first along the inliers'' rays), `few_features` (under 100 lifted), `set_replaced` (a new import replaced the set meanwhile).'
        visible_share: {type: [number, 'null'], minimum: 0, maximum: 1, description: 'Share of the inliers'' 3D points that the mesh shows first from the refined camera centre (null when not checked).'}
        features: {type: [integer, 'null'], minimum: 0, description: Features of the new keyframe, lifted with the mesh's depth.}
    UsedIntrinsics:
      type: object
      required: [fx, fy, cx, cy, source]
      properties:
        fx: {type: number}
        fy: {type: number}
        cx: {type: number}
        cy: {type: number}
        source:
          type: string
          enum: [request, exif, default]
    MatchedKeyframe:
      type: object
      required: [id, name, source, matches, inliers]
      properties:
        id: {type: integer, format: int64}
        name: {type: string}
        source:
          type: string
          enum: [shortlist, retrieval, guided]
          description: 'Why it was matched against: `shortlist` (near the coarse pose: the prior, or PoseNet''s), `retrieval` (found by place recognition, or with a prior and `retrieval_k` by hashed votes), `guided` (near the first solved pose, added for guided re-matching).'
        matches: {type: integer, minimum: 0, description: Correspondences it gave (after guided re-matching when that ran).}
        inliers: {type: integer, minimum: 0}
    SpaceRef:
      type: object
      required: [number, name, storey]
      properties:
        number: {type: string}
        name: {type: string}
        storey: {type: string}
    Timings:
      type: object
      required: [decode, coarse, features, retrieval, matching, pnp, guided, total]
      description: Milliseconds per stage.
      properties:
        decode: {type: number}
        coarse: {type: number}
        features: {type: number}
        retrieval: {type: number, description: 'Place recognition (without a prior, or near a prior whose nearest keyframes gave no pose): the vocabulary''s ranking and its re-ranking by the candidates'' verified matches; 0 when it did not run.'}
        matching: {type: number}
        pnp: {type: number, description: The first PnP-RANSAC.}
        guided: {type: number, description: Guided re-matching and its re-solves (0 when it did not run).}
        total: {type: number}
    Localization:
      type: object
      required: [id, created_at, stored, pose, frame, refined, reason, coarse_pose, coarse_source, feature_kind, guided_rounds,
                 inliers, hidden_inliers, inlier_ratio, reprojection_error_px, correspondences, keyframes, intrinsics,
                 image_size, space, timings_ms, model_sha256, retrieval, position_std_m, kept]
      properties:
        id: {type: string, description: 'The localization''s id (a UUID); in the history when `stored`.'}
        created_at: {type: string, format: date-time}
        stored: {type: boolean, description: Whether it is kept in the project's history.}
        pose: {$ref: '#/components/schemas/Pose'}
        frame: {type: string, enum: [world_from_camera]}
        refined: {type: boolean, description: Whether PnP refined the pose; false means `pose` is the coarse pose.}
        reason:
          type: [string, 'null']
          description: 'Why it was not refined: `no_keyframes` (the project has none), `too_few_matches` (fewer than 20 correspondences), `too_few_inliers` (no pose with enough inliers: 12 to start guided re-matching, 30 after it, `--min-inliers`; inliers that the set''s mesh hides from the camera do not count, `hidden_inliers`), `weak_support` (after guided re-matching fewer than 20 % of the re-matched correspondences agree with the pose), `inliers_clustered` (the inliers cover fewer than 4 cells of a 6 x 4 grid over the photo), `ill_conditioned` (the inliers leave the camera position undetermined: its standard deviation along the weakest direction over `--max-position-std-m`, 0.1 m by default; e.g. points on one flat wall), `ambiguous_pose` (the inliers lie near one plane, and the other pose such points allow, more than 25 cm or 5 deg away, explains at least 70 % as many correspondences: `--max-rival-share`), `steered_by_few` (the keyframes that gave at least a tenth of the inliers, refitted alone, put the camera more than 5 cm and more than 3 of their fit''s standard deviations away: a few matches from elsewhere decided the pose, `--max-support-shift-sigmas`), `ambiguous_place` (without a prior: two places far apart both fit the photo with comparable support), `no_place_found` (without a prior: no place tried gave a pose), `pnp_failed`, `features_failed`, `refine_disabled` (`options.refine` false).'
        coarse_pose: {$ref: '#/components/schemas/Pose'}
        coarse_source:
          type: string
          enum: [posenet, prior, retrieval]
          description: 'Where `coarse_pose` came from: the PoseNet model, the request''s prior, or (neither) the pose of the keyframe place recognition ranked first.'
        feature_kind:
          type: [string, 'null']
          enum: [orb, sift, null]
          description: The feature kind of the keyframe set the photo was matched against (null without keyframes).
        guided_rounds: {type: integer, minimum: 0, description: 'Rounds of guided re-matching run after the first pose (0: none).'}
        inliers: {type: integer, minimum: 0}
        hidden_inliers: {type: integer, minimum: 0, description: 'Inliers of the final pose that the keyframe set''s mesh hides from its camera (a surface stands more than 10 cm, or 5 % of the distance, in front of the point), left out of `inliers` and of every check on them; 0 for a set without a mesh.'}
        inlier_ratio: {type: number, minimum: 0, maximum: 1}
        reprojection_error_px:
          type: [number, 'null']
          description: Median reprojection error of the inliers, pixels of the uploaded photo.
        correspondences: {type: integer, minimum: 0, description: 2D-3D correspondences pooled from the matched keyframes (the last RANSAC's input; after guided re-matching when that ran).}
        keyframes:
          type: array
          items: {$ref: '#/components/schemas/MatchedKeyframe'}
        intrinsics: {$ref: '#/components/schemas/UsedIntrinsics'}
        image_size:
          type: array
          description: '`[width, height]` of the upright photo, pixels.'
          items: {type: integer}
          minItems: 2
          maxItems: 2
        space:
          oneOf:
            - $ref: '#/components/schemas/SpaceRef'
            - type: 'null'
          description: The room whose footprint and z range contain the position.
        timings_ms: {$ref: '#/components/schemas/Timings'}
        model_sha256: {type: [string, 'null'], description: The PoseNet model used (null with a prior or without a model).}
        retrieval:
          oneOf:
            - $ref: '#/components/schemas/Retrieval'
            - type: 'null'
          description: What place recognition did (without a prior, or with a prior whose nearest keyframes gave no pose, when place recognition within 5 m of it was tried, whether or not it refined); null otherwise.
        position_std_m:
          type: [number, 'null']
          description: The refined pose's uncertainty from the final fit, the camera centre's standard deviation along its least determined direction, metres (null when no pose was fitted).
        kept:
          oneOf:
            - $ref: '#/components/schemas/KeptReport'
            - type: 'null'
          description: Whether the photo was kept as a keyframe (null unless `options.keep`).
    Retrieval:
      type: object
      required: [ranked, places, ms]
      properties:
        ranked:
          type: array
          description: Keyframe ids ranked by place recognition, best first (at most `--places-candidates`, 100 by default, or `--places-candidates-share` of the keyframes searched, a tenth by default, if more).
          items: {type: integer, format: int64}
        places:
          type: array
          description: The places matched and solved, in order.
          items:
            type: object
            required: [keyframes, score, source, outcome, inliers]
            properties:
              keyframes:
                type: array
                items: {type: integer, format: int64}
              score: {type: number, description: The sum of its keyframes' retrieval scores (each a cosine of TF-IDF vectors).}
              source: {type: string, enum: [retrieval, posenet], description: '`posenet`: the keyframes around the model''s coarse pose.'}
              outcome: {type: string, description: '`refined`, or why not (the reasons of `reason`).'}
              inliers: {type: integer, minimum: 0}
        ms: {type: number, description: Milliseconds ranking, re-ranking and grouping took.}
    LocalizationPage:
      type: object
      required: [localizations, next_cursor]
      properties:
        localizations:
          type: array
          items: {$ref: '#/components/schemas/Localization'}
        next_cursor: {type: [string, 'null']}
    InlierMatch:
      type: object
      required: [uv_in_photo, uv_in_keyframe, point_in_world]
      properties:
        uv_in_photo:
          type: array
          items: {type: number}
          minItems: 2
          maxItems: 2
        uv_in_keyframe:
          type: array
          items: {type: number}
          minItems: 2
          maxItems: 2
        point_in_world:
          type: array
          items: {type: number}
          minItems: 3
          maxItems: 3
    KeyframeMatches:
      type: object
      required: [keyframe_id, keyframe_name, inliers]
      properties:
        keyframe_id: {type: integer, format: int64}
        keyframe_name: {type: string}
        inliers:
          type: array
          items: {$ref: '#/components/schemas/InlierMatch'}
    LocalizationDetail:
      allOf:
        - $ref: '#/components/schemas/Localization'
        - type: object
          required: [image_width, image_height, thumbnail_scale, matches]
          properties:
            image_width: {type: integer, description: The uploaded photo's width, pixels.}
            image_height: {type: integer}
            thumbnail_scale: {type: number, description: Thumbnail pixels per photo pixel.}
            matches:
              type: array
              description: The PnP inliers per matched keyframe, best keyframe first.
              items: {$ref: '#/components/schemas/KeyframeMatches'}
