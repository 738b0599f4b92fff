//! Learned dynamics models (probabilistic ensembles). See issue 4.
