-- bimloc's storage, version 4: an import's uploaded archive is stored with its job, so that any
-- replica can run a queued import, and a live replica can run again an import whose replica died.
--
-- The replica that receives an upload validates it, creates the job (`queued`, owned by it and
-- held by its lease while the archive is written), writes the archive in chunks, then sets
-- `params` and lets go of the job (`owner` null): from then on any replica may claim it. A job
-- whose replica died while it ran goes back to the queue (at most 3 runs in all); one whose
-- upload was never completed fails as `interrupted`. The chunks are deleted when the job ends,
-- in the transaction that ends it.

create table job_upload (
    job_id text not null references job (id) on delete cascade, -- the import job the archive was uploaded for
    seq    integer not null,          -- chunk number: 0, 1, ... in the archive's order
    data   blob not null,             -- up to 4 MiB of the archive
    primary key (job_id, seq)
);
alter table job add column params text; -- JSON that lets any replica run the job (an import: force, feature kind, upload size and chunk count); null: the job is run where it was created (or its upload is not complete)
alter table job add column attempts integer not null default 0; -- how many times a replica started running the job
