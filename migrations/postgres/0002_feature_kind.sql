-- bimloc's storage, version 2 (PostgreSQL): keyframe sets of more than one feature kind.
--
-- A set's features are all of one kind, chosen at import: `orb` (256-bit ORB descriptors) or
-- `sift` (SIFT descriptors as OpenCV computes them, 128 values of 0-255; RootSIFT is taken when
-- matching). From this version on, keyframe_feature.descriptors holds n x 32 u8 (orb) or
-- n x 128 u8 (sift) by the set's feature_kind; the rest of keyframe_feature is unchanged.
-- Sets stored before this version are ORB.

alter table keyframe_set add column feature_kind text not null default 'orb'
    check (feature_kind in ('orb', 'sift')); -- descriptor kind of every feature of the set (also in feature_config)
