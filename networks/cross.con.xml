<?xml version="1.0" encoding="UTF-8"?>
<!-- Every movement except U-turns, each with pass="true": right-of-way disabled. -->
<connections>
    <connection from="S2C" to="C2E" fromLane="0" toLane="0" pass="true"/>
    <connection from="S2C" to="C2N" fromLane="0" toLane="0" pass="true"/>
    <connection from="S2C" to="C2W" fromLane="0" toLane="0" pass="true"/>
    <connection from="E2C" to="C2S" fromLane="0" toLane="0" pass="true"/>
    <connection from="E2C" to="C2N" fromLane="0" toLane="0" pass="true"/>
    <connection from="E2C" to="C2W" fromLane="0" toLane="0" pass="true"/>
    <connection from="N2C" to="C2S" fromLane="0" toLane="0" pass="true"/>
    <connection from="N2C" to="C2E" fromLane="0" toLane="0" pass="true"/>
    <connection from="N2C" to="C2W" fromLane="0" toLane="0" pass="true"/>
    <connection from="W2C" to="C2S" fromLane="0" toLane="0" pass="true"/>
    <connection from="W2C" to="C2E" fromLane="0" toLane="0" pass="true"/>
    <connection from="W2C" to="C2N" fromLane="0" toLane="0" pass="true"/>
</connections>
