"""Readers of the fish data formats (LIMBS `.mat` files, Bode CSV tables)."""
