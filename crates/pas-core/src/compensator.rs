//! NN feedforward for both axes: two 2-input networks or one 4-input network.
