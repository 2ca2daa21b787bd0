"""Identification: the multiple-shooting NLP (layout, interval sensitivities, Jacobian
assembly, IPOPT), the condensed Gauss–Newton form, the problem/result API with
multistart, the thesis' procedure and single-shooting peers, identifiability."""
