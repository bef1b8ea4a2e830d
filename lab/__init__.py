"""The lab: training, evaluation, benchmarks, load and fuzz drivers (``irfix-lab``).

It imports the product (``service``, ``tiles``, ``models``); the product never imports it.
"""
