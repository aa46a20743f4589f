"""The NTCIP 1202 field path: the object model and phase mapping (ntcip), the SNMP client
(snmp) and the bridge that turns green plans into phase control (bridge)."""
