"""The closed-loop benchmark: the paper's Table 1 in the shipped simulator."""
