"""Mining stage: route store, Markov model, segment energy, exhaust, flows (d_s is ingested: pipeline.ingest.density)."""
