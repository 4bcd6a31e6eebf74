//! The NN of eqs (5)-(15): sigmoid hidden layer, linear 0.1-gain output, BPG update.
