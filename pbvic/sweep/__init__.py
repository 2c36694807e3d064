"""`pbvic sweep`: Monte-Carlo campaigns of lockstep simulations over distributions of scenario keys."""
