"""The paper's baselines: ICP, CHSEL, and SCOPE with its contact particle filter."""
