//! Closed-loop evaluation tasks: observation-dependent trajectory models and scoring.
