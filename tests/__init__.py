"""The tests, one folder per package of the code; `synthetic/` holds the scenes they share with bench/."""
