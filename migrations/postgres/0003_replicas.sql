-- bimloc's storage, version 3 (PostgreSQL): jobs held by a lease, so that replicas sharing one database can
-- tell a running job from one whose replica died.
--
-- A job's owner renews its lease while the job is queued or running; a job whose lease has
-- expired belongs to a replica that is gone, and any replica fails it with code `interrupted`
-- and deletes the staging keyframe set it was writing.

alter table job add column owner text; -- the replica (host, pid, random id) that runs the job
alter table job add column lease_expires_ms bigint;  -- Unix ms until which the owner holds the job
alter table keyframe_set add column job_id text references job (id) on delete set null; -- the import job writing a staging set
create index job_unfinished on job (status, lease_expires_ms);
create index keyframe_set_job on keyframe_set (job_id);
