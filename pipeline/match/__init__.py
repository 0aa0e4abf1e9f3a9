"""Map-matching stage: GPS fixes of each trip -> the sequence of segments driven.

Modules in data-flow order: :mod:`compact` (the network as arrays), :mod:`candidates`
(spatial index), :mod:`routing` (bounded shortest paths + cache), :mod:`hmm` (Newson & Krumm
model, Viterbi), :mod:`matcher` (the ``Matcher`` interface), :mod:`times` (enter/exit times),
:mod:`stage` (tables in, tables out, Dask), :mod:`evaluate` (precision / recall / RMF).
"""
