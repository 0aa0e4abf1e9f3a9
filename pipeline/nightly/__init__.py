"""The nightly batch: ``kerb.toml`` config, the incremental crash-safe chain, snapshots, lineage.

Modules: :mod:`~pipeline.nightly.config` (parse and check ``kerb.toml``),
:mod:`~pipeline.nightly.batch` (:func:`run_nightly`), :mod:`~pipeline.nightly.stages` (the stage
functions it calls), :mod:`~pipeline.nightly.state` (input fingerprints, table checksums),
:mod:`~pipeline.nightly.snapshot` (read-only copies for queries during a batch),
:mod:`~pipeline.nightly.lineage` (schedule/export -> input files), :mod:`~pipeline.nightly.demo`
(``make demo``).
"""
