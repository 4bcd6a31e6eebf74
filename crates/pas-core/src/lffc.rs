//! LFFC: the linear feedforward of eqs (1)-(2).
