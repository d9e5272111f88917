//! PAC-Bayes and concentration-bound arithmetic on the [0,1] scale (pure f64, no I/O).
