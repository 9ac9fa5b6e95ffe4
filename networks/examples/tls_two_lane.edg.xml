<?xml version="1.0" encoding="UTF-8"?>
<!-- Two lanes each way on every arm, 50 km/h (13.89 m/s). -->
<edges>
    <edge id="S2J" from="S" to="J" numLanes="2" speed="13.89"/>
    <edge id="J2S" from="J" to="S" numLanes="2" speed="13.89"/>
    <edge id="E2J" from="E" to="J" numLanes="2" speed="13.89"/>
    <edge id="J2E" from="J" to="E" numLanes="2" speed="13.89"/>
    <edge id="N2J" from="N" to="J" numLanes="2" speed="13.89"/>
    <edge id="J2N" from="J" to="N" numLanes="2" speed="13.89"/>
    <edge id="W2J" from="W" to="J" numLanes="2" speed="13.89"/>
    <edge id="J2W" from="J" to="W" numLanes="2" speed="13.89"/>
</edges>
