"""Pure domain: manifest schema, job DAG model, cost math, error tree. No I/O frameworks."""
