"""The paper's experiments (Tables I and II, MURP), their plots and the pipeline benchmark."""
